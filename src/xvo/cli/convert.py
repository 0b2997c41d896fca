"""``xvo convert kitti|nuscenes|argoverse2 ...``: public datasets -> the common layout."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataroot", required=True, help="the dataset's root folder, as downloaded")
    p.add_argument("--out", required=True, help="dataset root to write (sequences/, poses/)")
    p.add_argument("--link", choices=("symlink", "hardlink", "copy"), default="symlink",
                   help="how images reach --out (default symlink: no copy)")
    p.add_argument("--overwrite", action="store_true", help="redo sequences that are already complete")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("convert", help="convert KITTI, nuScenes or Argoverse 2 into the common layout",
                              description="Convert a public driving dataset into the common layout. "
                              "Resumable: complete sequences are skipped.")
    sub = p.add_subparsers(dest="dataset", metavar="DATASET", required=True)

    k = sub.add_parser("kitti", help="KITTI odometry (validate in place, or write a view)",
                       description="KITTI odometry already is the common layout. Without --out, validate it in "
                       "place; with --out, write a view (symlinks) with meta.json, e.g. for another camera.")
    k.add_argument("--dataroot", required=True, help="folder holding sequences/ (and usually poses/)")
    k.add_argument("--out", help="write a view here (default: only validate in place)")
    k.add_argument("--seqs", nargs="+", help="sequences (default: all)")
    k.add_argument("--camera", default="image_2", help="camera folder taken as image_2 (default image_2)")
    k.add_argument("--poses", help="folder of <seq>.txt ground truth (default DATAROOT/poses)")
    k.add_argument("--link", choices=("symlink", "hardlink", "copy"), default="symlink",
                   help="how images reach --out (default symlink: no copy)")
    k.add_argument("--overwrite", action="store_true", help="rewrite a view that is already there")
    k.set_defaults(func=run_kitti)

    n = sub.add_parser("nuscenes", help="nuScenes CAM_FRONT key frames and sweeps",
                       description="nuScenes CAM_FRONT key frames and sweeps, from the devkit's JSON tables; "
                       "camera pose = ego_pose @ calibrated_sensor; region from log.location.")
    _common(n)
    n.add_argument("--version", default="v1.0-trainval", help="table folder under --dataroot (default v1.0-trainval)")
    n.add_argument("--scenes", nargs="+", help="scene names or tokens (default: all)")
    n.add_argument("--regions", nargs="+", help="only scenes of these log locations, e.g. singapore-hollandvillage")
    n.set_defaults(func=run_nuscenes)

    a = sub.add_parser("argoverse2", help="Argoverse 2 sensor logs, subsampled to 10 Hz",
                       description="Argoverse 2 sensor logs: one camera's images, city_SE3_egovehicle poses "
                       "(interpolated at the image times) and calibration, subsampled by timestamp.")
    _common(a)
    a.add_argument("--split", default="test", help="split folder under --dataroot (default test)")
    a.add_argument("--logs", nargs="+", help="log ids (default: all in the split)")
    a.add_argument("--camera", default="ring_front_center", help="camera (default ring_front_center; or stereo_front_left, ...)")
    a.add_argument("--fps", type=float, default=10.0, help="target rate (default 10)")
    a.set_defaults(func=run_argoverse2)


def _check_names(names: list[str] | None, what: str) -> None:
    """Flag values that become folder names, checked here so the error names the flag (the
    library checks them again, naming its parameter)."""
    from ..layout import check_name

    for name in names or ():
        check_name(name, what)


def run_kitti(args: argparse.Namespace) -> int:
    from ..data.convert.kitti import check_kitti, convert_kitti
    from ..layout import SequencePaths, read_meta

    _check_names(args.seqs, "--seqs: sequence name")
    if args.out:
        _check_names([args.camera], "--camera: camera folder")
        written = convert_kitti(args.dataroot, args.out, args.seqs, camera=args.camera, poses_dir=args.poses,
                                mode=args.link, overwrite=args.overwrite)
        print(f"wrote {len(written)} KITTI sequence(s) to {args.out}: {' '.join(written) or '(all complete already)'}")
        unposed = [s for s in written if read_meta(SequencePaths(Path(args.out), s).meta).get("poses") is False]
        if unposed:
            where = args.poses or str(Path(args.dataroot) / "poses")
            print(f"xvo convert: warning: no pose file in {where} for sequence(s) {' '.join(unposed)}: written without "
                  "ground truth (fine for xvo run and xvo label, not for training a teacher)", file=sys.stderr)
        return 0
    for info in check_kitti(args.dataroot, args.seqs):
        print(f"{info.seq}: {info.num_frames} frames, {'poses' if info.poses is not None else 'no poses'}, "
              f"{'calib' if info.has_calib else 'no calib'}: ok")
    return 0


def run_nuscenes(args: argparse.Namespace) -> int:
    from ..data.convert.nuscenes import convert_nuscenes

    written = convert_nuscenes(args.dataroot, args.out, args.version, args.scenes, args.regions, mode=args.link,
                               overwrite=args.overwrite, progress=not args.quiet)
    print(f"wrote {len(written)} nuScenes scene(s) to {args.out}")
    return 0


def run_argoverse2(args: argparse.Namespace) -> int:
    from ..data.convert.argoverse2 import convert_argoverse2

    _check_names(args.logs, "--logs: log id")
    written = convert_argoverse2(args.dataroot, args.out, args.split, args.logs, camera=args.camera, fps=args.fps,
                                 mode=args.link, overwrite=args.overwrite, progress=not args.quiet)
    print(f"wrote {len(written)} Argoverse 2 log(s) to {args.out}")
    return 0
