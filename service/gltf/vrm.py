"""VRM 1.0 avatars (`encode_vrm`): one human as a GLB with the `VRMC_vrm` extension, bound and
shown in the T-pose VRM asks for (`bind=t`, `service.gltf.bind`), its humanoid bones named as
VRM names them, and the licence of a generated body in its meta."""

from dataclasses import replace

from service.gltf.encoders import human_document
from service.gltf.template import DEFAULT_OPTIONS, GlbOptions, GlbTemplate, HumanGeometry

VRM = "VRMC_vrm"

# VRM 1.0's meta (specification/VRMC_vrm-1.0/meta.md): licenseUrl must be the VRM Public
# License's; the body itself is offered under CC0 1.0, as the MakeHuman assets of the template
# (through anny) are.
META = {
    "authors": ["DSPP humans service"],
    "licenseUrl": "https://vrm.dev/licenses/1.0/",
    "otherLicenseUrl": "https://creativecommons.org/publicdomain/zero/1.0/",
    "copyrightInformation": "Generated body, offered under CC0 1.0; its template is the "
                            "MakeHuman mesh of anny (CC0 1.0)",
    "avatarPermission": "everyone",
    "commercialUsage": "corporation",
    "creditNotation": "unnecessary",
    "allowRedistribution": True,
    "modification": "allowModificationRedistribution",
}

# Unity's thumb is proximal, intermediate, distal; VRM's is metacarpal, proximal, distal.
_THUMB = {"ThumbProximal": "ThumbMetacarpal", "ThumbIntermediate": "ThumbProximal"}


def vrm_bone(unity: str) -> str:
    """A Unity HumanBodyBones name (`model.skinning.HUMANOID_BONES`) -> VRM 1.0's."""
    for side in ("Left", "Right"):
        for unity_name, vrm_name in _THUMB.items():
            if unity == side + unity_name:
                unity = side + vrm_name
    return unity[0].lower() + unity[1:]


def encode_vrm(template: GlbTemplate, body: HumanGeometry, name: str,
               options: GlbOptions = DEFAULT_OPTIONS) -> bytes:
    """One human as a VRM 1.0 file: T-pose bind with the skeleton resting in it (a VRM's rest;
    the body's own pose is not applied), Y-up facing +Z on y = 0, every humanoid bone of the
    skin in `VRMC_vrm.humanoid`. `options` give the influences, skeleton, compression, level of
    detail and bone frames; bind and layout are VRM's."""
    builder, gltf = human_document(template, [body], replace(options, bind="t", layout="row"),
                                   at_bind=True)
    index = gltf["nodes"].index()
    rows = template.skin(options.influences, options.skeleton).humanoid  # one body: no prefix
    gltf["extensions"] = {VRM: {
        "specVersion": "1.0",
        "meta": {"name": name, **META},
        "humanoid": {"humanBones": {vrm_bone(row["humanoid"]): {"node": index[row["node"]]}
                                    for row in rows}},
    }}
    builder.optional_extensions.add(VRM)  # readers look for it in extensionsUsed
    return builder.glb(gltf)
