"""GLBs in Blender: import each with the glTF importer's default options and print how far each
bone points from its child's head (the mean of its children's), in degrees; with --render, draw
the first file twice with Cycles, its armature at rest (the bind pose) and posed.

Runs under a Python that has Blender as a module, not the project's (bpy pins its own numpy):
    python3.11 -m venv /tmp/bpy && /tmp/bpy/bin/pip install bpy==4.5.18
    /tmp/bpy/bin/python tools/blender_glb.py human.glb [more.glb ...] [--render out.png]
"""

import argparse
import math

import bpy
from mathutils import Vector


def bone_angles(path: str) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=path)
    armature = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    angles = []
    for bone in armature.data.bones:
        if not bone.children:
            continue
        along = sum((c.head_local for c in bone.children), Vector()) / len(bone.children)
        along -= bone.head_local
        if along.length > 1e-6:
            direction = bone.tail_local - bone.head_local
            angles.append((math.degrees(direction.angle(along)), bone.name))
    angles.sort()
    print(f"{path}: {len(armature.data.bones)} bones, angle to their children: median "
          f"{angles[len(angles) // 2][0]:.2f}, largest {angles[-1][0]:.2f} ({angles[-1][1]})")


def render(path: str, out: str) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    for k, shift in enumerate((-0.9, 0.9)):
        before = set(scene.objects)
        bpy.ops.import_scene.gltf(filepath=path)
        for o in set(scene.objects) - before:
            if o.parent is None:
                o.location.x += shift
            if o.type == "ARMATURE" and k == 0:
                o.data.pose_position = "REST"  # the bind pose
    scene.render.engine, scene.cycles.samples, scene.cycles.device = "CYCLES", 16, "CPU"
    scene.render.resolution_x, scene.render.resolution_y = 720, 480
    camera = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    scene.collection.objects.link(camera)
    camera.location = Vector((0.8, -5.2, 1.3))
    camera.rotation_euler = (Vector((0.0, 0.0, 0.85)) - camera.location).to_track_quat(
        "-Z", "Y").to_euler()
    scene.camera = camera
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    scene.collection.objects.link(sun)
    sun.rotation_euler, sun.data.energy = (math.radians(50), 0.0, math.radians(30)), 3.0
    scene.world = bpy.data.worlds.new("world")
    scene.world.use_nodes = True
    scene.world.node_tree.nodes["Background"].inputs[1].default_value = 0.8
    scene.render.filepath = out
    bpy.ops.render.render(write_still=True)
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+")
    parser.add_argument("--render", help="a PNG of the first file, at rest and posed")
    args = parser.parse_args()
    for path in args.files:
        bone_angles(path)
    if args.render:
        render(args.files[0], args.render)


if __name__ == "__main__":
    main()
