"""``xvo import``: the authors' released files -> xvo's formats (docs/model.md, "Released checkpoints")."""

from __future__ import annotations

import argparse

EPILOG = """\
kinds:
  xvo-official  a released XVO training checkpoint (teacher xvo_kitti_sl, student xvo_nusc_ytb_ssl,
                or any model_ep-NNN.pt of the released code) -> a checkpoint for `xvo run`,
                `xvo evaluate`, `xvo export`, `xvo label` (model preset `released`)
  maskflownet   MaskFlownet weights (8caNov12-1532_300000.pth) -> encoder weights for the training
                key `init_encoder:` with `model: released` (the paper's initialisation)

The files are read by a restricted unpickler: tensors and plain containers only, optimiser and
scheduler objects kept as inert data; a file that asks to run anything else is refused.
Examples:
  xvo import xvo-official xvo_kitti_sl.pt --out weights/xvo_kitti_sl.safetensors
  xvo import maskflownet 8caNov12-1532_300000.pth --out weights/maskflownet_kitti.safetensors
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("import", help="import the authors' released checkpoints or MaskFlownet weights",
                              description="Convert the authors' released XVO checkpoints, or the MaskFlownet "
                              "weights the paper's encoder starts from, to xvo's safetensors formats.",
                              epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", choices=["xvo-official", "maskflownet"], help="what the file is")
    p.add_argument("file", metavar="FILE", help="the released .pt / .pth file")
    p.add_argument("--out", required=True, metavar="FILE", help="output .safetensors (xvo-official: plus its .json)")
    p.add_argument("--euler-unit", choices=["deg", "rad"], default="deg",
                   help="xvo-official: the unit of the Euler angles the checkpoint regresses (default deg)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..errors import InputError
    from ..fileio import check_out_dir
    from ..model.released import import_maskflownet, import_xvo_checkpoint

    out = Path(args.out)
    if out.suffix != ".safetensors":
        raise InputError("--out must end in .safetensors", out)
    if out.is_dir():
        raise InputError("--out must be a file name, but a folder is there", out)
    check_out_dir(out.parent, "--out's folder")
    if args.kind == "xvo-official":
        path, report = import_xvo_checkpoint(args.file, out, euler_unit=args.euler_unit)
        print(report.summary())
        print(f"wrote {path} and {path.with_suffix('.json')} (model preset 'released')")
    else:
        path, report = import_maskflownet(args.file, out)
        print(report.summary())
        print(f"wrote {path}: start a teacher from it with `model: released` and `init_encoder: {path}`")
    return 0
