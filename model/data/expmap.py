"""CMU motion as exp-map text (the Li et al. 2018 processing, pack `cmu-expmap`): a reader.

One frame per line, 117 comma-separated floats: the root (Hips) position, then 38 exp-map
(axis-angle, radians) triplets of the CMU skeleton below, joint j at values 3+3j..5+3j. The
repository's forward kinematics (row vectors) is `xyz[i] = offset[i] @ G[parent] + xyz[parent]`,
`G[i] = R(r_i) @ G[parent]`: in column-vector form joint i turns by R(r_i)^T relative to its
parent, BVH-style (its rotation moves its children), and the offsets draw a world-aligned T-pose
(legs splayed like CMU's ASF). Row 0 of every file is the same reference pose, not motion: it is
dropped. The files carry no frame rate; the data fit CMU's 120 fps (walks at 1.1-1.3 m/s).
Joint names follow the CMU BVH conversion, so `mappings/cmu.toml` maps them.
"""

from pathlib import Path

import numpy as np
import torch

from model.data.bvh import _Joint, _skeleton
from model.data.retarget import Motion
from model.rotations import axis_angle_to_quat

FRAME_RATE = 120.0
VALUES = 117
# (name, parent index or -1, offset in CMU ASF units); "end" joints become End Sites.
JOINTS = [
    ("Hips", -1, (0, 0, 0)), ("LHipJoint", 0, (0, 0, 0)),
    ("LeftUpLeg", 1, (1.65674, -1.80282, 0.62477)), ("LeftLeg", 2, (2.5972, -7.13576, 0)),
    ("LeftFoot", 3, (2.49236, -6.8477, 0)), ("LeftToeBase", 4, (0.19704, -0.54136, 2.14581)),
    ("end", 5, (0, 0, 1.11249)), ("RHipJoint", 0, (0, 0, 0)),
    ("RightUpLeg", 7, (-1.6107, -1.80282, 0.62476)), ("RightLeg", 8, (-2.59502, -7.12977, 0)),
    ("RightFoot", 9, (-2.4678, -6.78024, 0)), ("RightToeBase", 10, (-0.23024, -0.63258, 2.13368)),
    ("end", 11, (0, 0, 1.11569)), ("LowerBack", 0, (0, 0, 0)),
    ("Spine", 13, (0.01961, 2.0545, -0.14112)), ("Spine1", 14, (0.01021, 2.06436, -0.05921)),
    ("Neck", 15, (0, 0, 0)), ("Neck1", 16, (0.00713, 1.56711, 0.14968)),
    ("Head", 17, (0.03429, 1.56041, -0.10006)), ("end", 18, (0.01305, 1.6256, -0.05265)),
    ("LeftShoulder", 15, (0, 0, 0)), ("LeftArm", 20, (3.54205, 0.90436, -0.17364)),
    ("LeftForeArm", 21, (4.86513, 0, 0)), ("LeftHand", 22, (3.35554, 0, 0)),
    ("LeftFingerBase", 23, (0, 0, 0)), ("LeftHandIndex1", 24, (0.66117, 0, 0)),
    ("end", 25, (0.53306, 0, 0)), ("LThumb", 23, (0, 0, 0)), ("end", 27, (0.5412, 0, 0.5412)),
    ("RightShoulder", 15, (0, 0, 0)), ("RightArm", 29, (-3.49802, 0.75994, -0.32616)),
    ("RightForeArm", 30, (-5.02649, 0, 0)), ("RightHand", 31, (-3.36431, 0, 0)),
    ("RightFingerBase", 32, (0, 0, 0)), ("RightHandIndex1", 33, (-0.73041, 0, 0)),
    ("end", 34, (-0.58887, 0, 0)), ("RThumb", 32, (0, 0, 0)),
    ("end", 36, (-0.59786, 0, 0.59786)),
]


class ExpmapError(ValueError):
    pass


def read_expmap(path: Path | str, frame_rate: float = FRAME_RATE) -> Motion:
    """Parse an exp-map text file -> Motion (row 0, the reference pose, dropped); raise
    ExpmapError naming the file (and line) if it is malformed."""
    path = Path(path)
    try:
        lines = [line for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    except (OSError, UnicodeDecodeError) as error:
        raise ExpmapError(f"{path}: cannot read ({error})") from None
    rows = []
    for number, line in enumerate(lines, start=1):
        try:
            values = [float(v) for v in line.split(",")]
        except ValueError:
            raise ExpmapError(f"{path}, line {number}: not comma-separated numbers") from None
        if len(values) != VALUES:
            raise ExpmapError(f"{path}, line {number}: {len(values)} values, expected {VALUES} "
                              "(root position + 38 exp-map triplets)")
        rows.append(values)
    if len(rows) < 2:
        raise ExpmapError(f"{path}: needs the reference row and at least one frame")
    values = np.array(rows[1:], dtype=np.float64)
    if not np.isfinite(values).all():
        raise ExpmapError(f"{path}: a value is not finite")
    kept = [j for j, (name, _, _) in enumerate(JOINTS) if name != "end"]
    rotvecs = torch.from_numpy(values[:, 3:].reshape(len(values), 38, 3)[:, kept])
    quats = axis_angle_to_quat(-rotvecs)  # R(r)^T: the inverse rotation
    return Motion(expmap_skeleton(), quats, 1.0 / frame_rate, values[:, :3].copy())


def expmap_skeleton():
    """The 29 joints (end nodes folded into End Sites) as a SourceSkeleton, CMU ASF units."""
    index, joints = {}, []
    for j, (name, parent, offset) in enumerate(JOINTS):
        if name == "end":
            joints[index[parent]].end_site = np.array(offset, dtype=np.float64)
            continue
        index[j] = len(joints)
        joints.append(_Joint(name, index[parent] if parent >= 0 else -1,
                             np.array(offset, dtype=np.float64)))
    return _skeleton(joints)
