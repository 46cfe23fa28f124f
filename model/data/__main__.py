"""python -m model.data {shapes,poses,mocap,preview}: build the data sets and their previews."""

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

    poses = commands.add_parser(
        "poses", help="retarget mocap onto the Anny rig (default: DeepMimic and the committed "
        "CMU clips, model/data/mocap)")
    poses.add_argument("--out", type=Path, default=DEFAULT_ROOT / "poses")
    poses.add_argument("--shapes", type=Path, default=DEFAULT_ROOT / "shapes",
                       help="shape data set whose template gives the Anny rest skeleton")
    poses.add_argument("--seed", type=int, default=0)
    poses.add_argument("--bvh", type=Path, help="a BVH file or a folder of them, instead of "
                       "the default set")
    poses.add_argument("--asf", type=Path, help="a folder of ASF/AMC files (CMU layout: "
                       "NN/NN.asf, NN/NN_MM.amc) or one AMC file, instead of the default set")
    poses.add_argument("--mapping", type=Path, help="TOML joint-name mapping for --bvh or --asf "
                       "(model/data/mappings/cmu.toml, cmu-asf.toml)")
    poses.add_argument("--categories", type=Path, help="TOML file of clip = category under "
                       "[clips] (default: model/data/mocap/categories.toml; others: 'other')")
    poses.add_argument("--fps", type=float, default=30.0,
                       help="resample every clip to this frame rate (0: keep each clip's own)")
    poses.add_argument("--no-mirror", action="store_true")

    mocap = commands.add_parser("mocap", help="write the compact form of ASF/AMC clips that "
                                "the default pose set reads (model/data/mocap/cmu)")
    mocap.add_argument("--asf", type=Path, required=True, help="folder of ASF/AMC files")
    mocap.add_argument("--out", type=Path, default=Path("model/data/mocap/cmu"))
    mocap.add_argument("--source-fps", type=float, default=120.0)
    mocap.add_argument("--fps", type=float, default=30.0)

    packs = commands.add_parser("packs", help="import the motion capture packs of ../shared/mocap "
                                "into the compact retargeted form (model/data/mocap/PACK)")
    packs.add_argument("--shared", type=Path, default=Path("../shared/mocap"))
    packs.add_argument("--out", type=Path, default=Path("model/data/mocap"))
    packs.add_argument("--shapes", type=Path, default=DEFAULT_ROOT / "shapes",
                       help="shape data set whose template gives the Anny rest skeleton")
    packs.add_argument("--pack", action="append", help="only this pack (repeatable)")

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
        return run_poses(args)
    elif args.command == "mocap":
        from model.data.asf import write_compact

        index = write_compact(args.asf, args.out, args.source_fps, args.fps,
                              provenance=f"written by python -m model.data mocap from {args.asf}")
        frames = sum(clip["frames"] for clip in index["clips"].values())
        print(f"{len(index['clips'])} clips, {frames} frames at {args.fps:g} fps in {args.out}")
    elif args.command == "packs":
        from model.data.packs import import_packs

        for name, index in import_packs(args.shared, _template(args.shapes), args.out,
                                        args.pack).items():
            frames = sum(clip["frames"] for clip in index["clips"].values())
            print(f"{name}: {len(index['clips'])} clips, {frames} frames at 30 fps, "
                  f"{len(index['duplicates'])} copies of earlier CMU trials dropped")
    elif args.command == "preview":
        from model.data.preview import preview, preview_bundle

        paths = (preview_bundle(args.bundle, args.out, seed=args.seed) if args.bundle
                 else preview(args.shapes, args.poses, args.out, seed=args.seed))
        for path in paths:
            print(f"wrote {path}")
    return 0


def run_poses(args) -> int:
    from model.data import poses

    if (args.bvh is not None or args.asf is not None) and args.mapping is None:
        raise ValueError("--bvh and --asf need --mapping (see model/data/mappings/cmu.toml and "
                         "cmu-asf.toml)")
    if args.bvh is not None and args.asf is not None:
        raise ValueError("give --bvh or --asf, not both (build two data sets)")
    if args.fps < 0:
        raise ValueError(f"--fps must be positive (or 0 to keep each clip's rate), got {args.fps}")
    frame_rate = args.fps or None
    template = _template(args.shapes)
    if args.bvh is None and args.asf is None:
        clips, everyday = poses.default_clips(template, frame_rate or poses.FRAME_RATE,
                                              args.categories or poses.CATEGORIES)
        frame_rate = frame_rate or poses.FRAME_RATE
    else:
        labels, everyday = (poses.read_categories(args.categories) if args.categories
                            else ({}, []))
        if args.bvh is not None:
            from model.data.bvh import bvh_paths, read_bvh

            motions = [(path.stem, path, read_bvh(path)) for path in bvh_paths(args.bvh)]
        else:
            from model.data.asf import amc_paths, read_asf_amc, read_mapping_rate

            rate = read_mapping_rate(args.mapping)
            motions = [(amc.stem, amc, read_asf_amc(asf, amc, rate))
                       for asf, amc in amc_paths(args.asf)]
        clips = poses.mocap_clips(motions, args.mapping, template, frame_rate, labels,
                                  "bvh" if args.bvh is not None else "asf")
    meta = poses.build_poses(args.out, template, seed=args.seed, clips=clips,
                             mirror=not args.no_mirror, frame_rate=frame_rate, everyday=everyday)
    print(f"{meta['count']} poses in {args.out}, splits {meta['splits']}")
    print(category_lines(meta))
    return 0


def _template(shapes: Path) -> dict:
    """The Anny rest skeleton: from a shape data set where there is one, else from anny."""
    from model.data.shapes import ShapeData, load_anny, template_assets

    return (ShapeData(shapes).template if (shapes / "meta.json").exists()
            else template_assets(load_anny()))


def category_lines(meta: dict) -> str:
    """The clips and frames (before mirroring) per category and split, as a small table."""
    rows = [f"{'category':<12} {'clips':>5} {'frames':>7}   train (clips/frames)   val   test"]
    for name, entry in meta["categories"].items():
        splits = "   ".join(f"{entry['splits'][s]['clips']}/{entry['splits'][s]['frames']}"
                           for s in ("train", "val", "test"))
        rows.append(f"{name:<12} {entry['clips']:>5} {entry['frames']:>7}   {splits}")
    return "\n".join(rows)


if __name__ == "__main__":
    sys.exit(main())
