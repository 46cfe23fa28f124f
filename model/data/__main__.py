"""python -m model.data {shapes,poses,preview}: build the data sets and their previews."""

import argparse
import sys
from pathlib import Path

DEFAULT_ROOT = Path("data")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.data", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    shapes = commands.add_parser("shapes", help="draw bodies from anny")
    shapes.add_argument("--count", type=int, default=10_000)
    shapes.add_argument("--seed", type=int, default=0)
    shapes.add_argument("--out", type=Path, default=DEFAULT_ROOT / "shapes")
    shapes.add_argument("--children", action="store_true", help="ages 2-80 instead of 18-80")
    shapes.add_argument("--asymmetric", action="store_true",
                        help="draw left and right local changes independently")
    shapes.add_argument("--batch-size", type=int, default=256)

    poses = commands.add_parser("poses", help="retarget mocap onto the Anny rig")
    poses.add_argument("--out", type=Path, default=DEFAULT_ROOT / "poses")
    poses.add_argument("--shapes", type=Path, default=DEFAULT_ROOT / "shapes",
                       help="shape data set whose template gives the Anny rest skeleton")
    poses.add_argument("--seed", type=int, default=0)
    poses.add_argument("--bvh", type=Path, help="a BVH file or a folder of them, instead of "
                       "the DeepMimic clips")
    poses.add_argument("--mapping", type=Path, help="TOML joint-name mapping for --bvh")
    poses.add_argument("--no-mirror", action="store_true")

    preview = commands.add_parser("preview", help="contact sheets of shapes and poses")
    preview.add_argument("--shapes", type=Path, default=DEFAULT_ROOT / "shapes")
    preview.add_argument("--poses", type=Path, default=DEFAULT_ROOT / "poses")
    preview.add_argument("--out", type=Path, default=Path("docs/images"))
    preview.add_argument("--seed", type=int, default=0)
    preview.add_argument("--bundle", type=Path, help="render this bundle's samples instead")

    args = parser.parse_args(argv)
    try:
        return run(args)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


def run(args) -> int:
    if args.command == "shapes":
        from model.data.shapes import build_shapes

        if args.count < 1:
            raise ValueError(f"--count must be at least 1, got {args.count}")
        meta = build_shapes(args.count, args.seed, args.out, children=args.children,
                            symmetric=not args.asymmetric, batch_size=args.batch_size)
        print(f"{meta['count']} bodies in {args.out} ({meta['bodies_per_second']} bodies/s), "
              f"splits {meta['splits']}")
    elif args.command == "poses":
        from model.data.poses import build_poses
        from model.data.shapes import ShapeData, load_anny, template_assets

        if args.bvh is not None and args.mapping is None:
            raise ValueError("--bvh needs --mapping (see model/data/mappings/cmu.toml)")
        template = (ShapeData(args.shapes).template if (args.shapes / "meta.json").exists()
                    else template_assets(load_anny()))
        clips = None
        if args.bvh is not None:
            from model.data.bvh import bvh_clips

            clips = bvh_clips(args.bvh, args.mapping, template)
        meta = build_poses(args.out, template, seed=args.seed, clips=clips,
                           mirror=not args.no_mirror)
        print(f"{meta['count']} poses in {args.out}, splits {meta['splits']}")
    elif args.command == "preview":
        from model.data.preview import preview, preview_bundle

        paths = (preview_bundle(args.bundle, args.out, seed=args.seed) if args.bundle
                 else preview(args.shapes, args.poses, args.out, seed=args.seed))
        for path in paths:
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
