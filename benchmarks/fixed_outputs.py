"""A refactor's proof: a fixed set of commands whose outputs must not change, bit for bit.

    PYTHONPATH=/old/tree/src .venv/bin/python benchmarks/fixed_outputs.py --out /tmp/before
    PYTHONPATH=src            .venv/bin/python benchmarks/fixed_outputs.py --out /tmp/after
    .venv/bin/python benchmarks/fixed_outputs.py --compare /tmp/before /tmp/after

The set (about a minute on 2 cores, one thread each, so that training is deterministic):

1. ``xvo synth``: two short drives of the ``kitti`` preset at scale 0.1 (frames, poses, flow,
   depth, audio);
2. ``xvo train`` for six steps of three networks at low resolution: the ``small`` XVO teacher
   (pretrained encoder), the ``plain-cnn`` peer and the ``flow-cnn`` peer with texture and
   exact flow in half the pairs;
3. ``xvo run`` of each trained model and of the shipped default model on the first drive;
4. ``xvo evaluate`` of every run against the drive's ground truth.

The manifest (``manifest.json``) holds the SHA-256 of every output file except what records
when or where it ran: checkpoint sidecars (``.json`` beside ``.safetensors``: dates, versions),
logs, TensorBoard events, progress files and plots. Before hashing, the run folder's own path
becomes ``<OUT>`` in text files, and durations (keys ending in ``_s``) leave JSON files and
training states (``.pt``, read with ``weights_only=True`` and hashed tensor by tensor). Model sidecars' configurations are
compared separately, as parsed configs (``configs``), so that a sidecar format change shows as
such. ``--compare A B`` lists every file whose hash differs or that only one side has (exit 1).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

ROWS = {
    "small": ["model=small", "init_encoder=builtin", 'model_overrides=["input_size=[48,80]"]'],
    "plain-cnn": ["model=plain-cnn", "init_encoder=null", "freeze=[]", 'model_overrides=["input_size=[48,80]","cnn.channels=[8,8,8,8]"]'],
    "flow-cnn": ["model=flow-cnn", "init_encoder=null", "freeze=[]", "exact_flow_prob=0.5",
                 'model_overrides=["input_size=[48,160]","cnn.channels=[8,8,8,8,8]","cnn.texture=true"]'],
}
SKIP_SUFFIXES = (".log", ".png", ".pdf", ".svg", ".jsonl")
SKIP_PARTS = ("tensorboard", "events.out")


def xvo(*args: str, env: dict) -> None:
    subprocess.run([sys.executable, "-m", "xvo", *args], check=True, env=env)


def run_set(out: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    data = out / "synth"
    xvo("synth", "--preset", "kitti", "--sequences", "2", "--frames", "10", "--scale", "0.1", "--seed", "0",
        "--exact", "--out", str(data), "--quiet", "--workers", "1", env=env)
    seq = sorted(p.name for p in (data / "sequences").iterdir())[0]
    models = {}
    for name, overrides in ROWS.items():
        run = out / f"train-{name}"
        xvo("train", "--config", "synthetic_teacher", "--out", str(run), "--quiet", f"data=[{{root: {data}}}]",
            "max_steps=6", "batch_size=4", "workers=0", "time_budget_s=null", "unc_start_step=2", "seed=0",
            "augment={crop_prob: 0.0, flip_prob: 0.5}", *overrides, env=env)
        models[name] = str(run / "model.safetensors")
    models["default"] = None
    for name, model in models.items():
        pred = out / f"run-{name}"
        xvo("run", str(data / "sequences" / seq), "--out", str(pred), "--quiet", "--no-plot", "--precision", "float32",
            *(["--model", model] if model else []), env=env)
        xvo("evaluate", "--gt", str(data / "poses" / f"{seq}.txt"), "--pred", str(pred / f"{seq}.txt"),
            "--out", str(out / f"eval-{name}"), env=env)
    write_manifest(out)


TEXT_SUFFIXES = (".txt", ".tum", ".csv", ".yaml", ".md", ".tex")


def canonical(value, out: str):
    """``value`` with the run folder's path as ``<OUT>``, durations dropped and tensors as hashes."""
    import torch

    if isinstance(value, dict):
        return {str(k): canonical(v, out) for k, v in value.items() if not str(k).endswith("_s")}
    if isinstance(value, list | tuple):
        return [canonical(v, out) for v in value]
    if isinstance(value, str):
        return value.replace(out, "<OUT>")
    if isinstance(value, torch.Tensor):
        t = value.detach().reshape(-1).contiguous()  # (1-D: a 0-d tensor has no byte view)
        return f"{t.dtype} {tuple(value.shape)} {hashlib.sha256(t.view(torch.uint8).numpy().tobytes()).hexdigest()}"
    return value


def file_hash(path: Path, out: str) -> str:
    if path.suffix == ".json":
        data = json.dumps(canonical(json.loads(path.read_text()), out), sort_keys=True).encode()
    elif path.suffix == ".pt":
        import torch

        data = json.dumps(canonical(torch.load(path, map_location="cpu", weights_only=True), out), sort_keys=True,
                          default=repr).encode()
    elif path.suffix in TEXT_SUFFIXES:
        data = path.read_text().replace(out, "<OUT>").encode()
    else:
        data = path.read_bytes()
    return hashlib.sha256(data).hexdigest()


def write_manifest(out: Path) -> None:
    hashes, configs = {}, {}
    for path in sorted(p for p in out.rglob("*") if p.is_file() and p.name != "manifest.json"):
        rel = str(path.relative_to(out))
        if path.suffix == ".json" and path.with_suffix(".safetensors").exists():
            configs[rel] = json.loads(path.read_text())["config"]
            continue
        if path.suffix in SKIP_SUFFIXES or any(s in rel for s in SKIP_PARTS):
            continue
        hashes[rel] = file_hash(path, str(out))
    (out / "manifest.json").write_text(json.dumps({"files": hashes, "configs": configs}, indent=1) + "\n")
    print(f"{len(hashes)} files hashed, {len(configs)} model configs: {out / 'manifest.json'}")


def compare(a: Path, b: Path) -> int:
    ma, mb = (json.loads((p / "manifest.json").read_text()) for p in (a, b))
    fa, fb = ma["files"], mb["files"]
    differ = sorted(k for k in fa.keys() & fb.keys() if fa[k] != fb[k])
    only = sorted(fa.keys() ^ fb.keys())
    for k in differ:
        print(f"differs: {k}")
    for k in only:
        print(f"only in {'A' if k in fa else 'B'}: {k}")
    same = len(fa.keys() & fb.keys()) - len(differ)
    print(f"{same} files identical, {len(differ)} differ, {len(only)} on one side only")
    if ma["configs"] != mb["configs"]:
        print("model sidecar configurations differ in layout or value (see the two manifests)")
    return 1 if differ or only else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", help="folder to run the set into (new or empty)")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"), help="two folders of earlier runs")
    ap.add_argument("--rehash", metavar="DIR", help="rewrite DIR's manifest (after a change to the hashing)")
    args = ap.parse_args(argv)
    if args.compare:
        return compare(Path(args.compare[0]), Path(args.compare[1]))
    if args.rehash:
        write_manifest(Path(args.rehash))
        return 0
    if not args.out:
        ap.error("--out or --compare is needed")
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        ap.error(f"{out} is not empty: the set must run from scratch")
    run_set(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
