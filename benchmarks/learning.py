"""The learning benchmark: does the network read metric motion from pixels, against peers?

    .venv/bin/python benchmarks/learning.py                    # render (cached), train both, report
    .venv/bin/python benchmarks/learning.py --budget 600       # seconds of training per model
    .venv/bin/python benchmarks/learning.py --models xvo cnn   # which models (default both)
    .venv/bin/python benchmarks/learning.py --seeds 0 1 2      # training seeds (mean +- std)
    .venv/bin/python benchmarks/learning.py --drives 2 --tag=-x2   # twice the training drives (4: four times)
    .venv/bin/python benchmarks/learning.py --busy-traffic --tag=-busy   # the same slices in busier streets
    .venv/bin/python benchmarks/learning.py --even-crossings --tag=-crossings  # intersections for slow slices too
    .venv/bin/python benchmarks/learning.py --add-missing --models xvo --seeds 0  # evaluate old runs on new sets
    .venv/bin/python benchmarks/learning.py --init-run RUN --models xvo-no-crop-wd-still-aux10-ft --tag=-ft
                                                               # fine-tune from runs/RUN/'s weights
    .venv/bin/python benchmarks/learning.py --average SOUP RUN RUN ...   # average fine-tunes of one start

A fixed synthetic data recipe, rendered once into ``out/bench-learning/data`` (reused on
later runs): the ``kitti`` preset (KITTI's camera) driving along 40-frame slices of REAL
trajectories (KITTI 00-06 and 08, nuScenes, Argoverse 2: real speed profiles with stops,
accelerations and turns), and held-out sequences of at least 200 frames along trajectories
no training slice comes from (KITTI 09 and 10, other nuScenes scenes and Argoverse 2 logs).
The same held-out drives are rendered again with a narrower (focal x 1.4) and a wider
(focal x 0.7) lens: the intrinsics gap. The real gap is ../shared/data/real/kitti07
(160 real KITTI frames with ground truth). A validation set of five more drives of the same
kind (other frames of KITTI 09 and 10, three other nuScenes scenes) is where settings are
compared, so that the held-out figures stay a test.

Each model trains for the same wall-clock budget on the same pairs (``xvo.train`` with the
model's config), then predicts every held-out sequence. Reported per model and per test set:
per-pair translation error (m), relative step-length error, yaw error (deg), and t_rel / r_rel /
ATE with no alignment (metric scale), next to the constant-motion baseline (the training mean
step), and the same figures with each pair's prediction averaged with its mirrored pair's
(``xvo run --mirror``). Learning curves (validation error against training time) go to ``learning.png``;
everything to ``results.json``. Needs ../shared/data (the trajectories and the real frames).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
if str(REPO / "benchmarks") not in sys.path:  # benchmarks/real.py, also when this file is loaded by path
    sys.path.insert(0, str(REPO / "benchmarks"))
SCALE = 0.26  # kitti preset at 0.26: 323 x 98 frames, the small model reads 96 x 160
TRAIN_FRAMES = 40
HELD_FRAMES = 200
# Moving traffic of the --busy-traffic slices relative to the preset's: more other road users whose
# motion the model must tell apart from its own (learning_breakdown.py --traffic measures how much
# they mislead it).
BUSY_TRAFFIC = (0.5, 4.0)
# Surface-detail contrast of the textured training worlds (SceneSettings.texture), uniform per slice:
# from the plain world (0; about as smooth as compressed dashcam video) to past the point where DIS
# stops reading more of the synthetic motion (measured by benchmarks/dis_fidelity.py: ~2).
TEXTURE = (0.0, 3.0)
# Intersections per km of the --even-crossings training worlds: about the density the generator's
# original rule gives a long world (one per whole 250 m), for every slice length. Under that rule a
# world under 250 m has none, and a 40-frame slice slower than about 1 m a frame drives through a
# world that short, so no slow training slice ever sees an intersection (the test drives, 200
# frames long, do).
EVEN_CROSSINGS_PER_KM = 4.0
# Share of the --streets training worlds built as a residential street (one lane each way, parked
# cars on both sides: xvo.synth.presets.STREET) instead of the two-lane-each-way avenue. On real
# KITTI the flow beside the road on the left is as large as on the right (parked cars and houses
# 4-10 m away on both sides); on an avenue it is half, so a model that reads speed from the
# roadside flow reads real streets too fast.
STREET_SHARE = 0.5


def _traj(path: Path) -> np.ndarray:
    from xvo.trajectory import read_trajectory

    return read_trajectory(path).poses


def recipe(drives: int = 1, busy_traffic: bool = False, even_crossings: bool = False, texture: bool = False,
           streets: bool = False) -> tuple[list, list, dict[str, list]]:
    """(training jobs, held-out jobs, {test set: jobs}) of the fixed data recipe.

    ``drives=2`` adds as many training slices again from the same training trajectories (KITTI
    slices halfway between the first ones, the other nuScenes scenes and Argoverse 2 logs of the
    same ranges); ``drives=4`` twice as many again (KITTI slices at the quarter points, two more
    nuScenes scenes of every seven, a second slice of every Argoverse 2 log). Each slice is its
    own world; the slices of a smaller recipe and every test drive stay as they are.
    ``busy_traffic``: every training slice with its own amount of moving traffic (vehicles and
    pedestrians), uniform between BUSY_TRAFFIC[0] and BUSY_TRAFFIC[1] times the preset's (the
    same slices, worlds and test drives otherwise). ``even_crossings``: every training world with
    EVEN_CROSSINGS_PER_KM intersections per km whatever its length (the same slices and test
    drives; new training worlds). ``texture``: every training world with fine surface detail of
    its own contrast, uniform in TEXTURE (the test drives keep the plain world; the set
    ``held-out-texture`` is the held-out drives with textures of their own). ``streets``: a
    STREET_SHARE of the training worlds are residential streets (the test drives keep the avenue)."""
    from xvo.synth.generate import sequence_seed
    from xvo.synth.jobs import SequenceJob

    if drives not in (1, 2, 4):
        raise ValueError(f"drives must be 1, 2 or 4, got {drives}")
    tr = SHARED / "trajectories"
    rng = np.random.default_rng(2026)
    train: list[SequenceJob] = []
    # KITTI (10 Hz): evenly spaced 40-frame slices of sequences 00-06 and 08 (07 is a real test set; 09, 10 held out).
    kitti = {seq: _traj(tr / "kitti" / f"{seq}.txt") for seq in ("00", "01", "02", "03", "04", "05", "06", "08")}
    slices = {"00": 30, "01": 8, "02": 30, "03": 5, "04": 2, "05": 18, "06": 8, "08": 28}

    def kitti_slices(prefix: str, shift: float) -> None:  # shift: a fraction of the spacing
        for seq, n_slices in slices.items():
            poses = kitti[seq]
            span = len(poses) - TRAIN_FRAMES - 1
            starts = np.linspace(0, span, n_slices) + shift * span / max(n_slices - 1, 1)
            for k, s in enumerate(np.minimum(starts, span).astype(int)):
                train.append(SequenceJob(f"k{seq}_{prefix}{k:02d}", "kitti", None, 0, poses[s : s + TRAIN_FRAMES]))

    kitti_slices("", 0.0)
    # nuScenes (12 Hz) and Argoverse 2 (10 Hz): one slice of each of 100 / 60 scenes.
    nus = sorted((tr / "nuscenes").glob("[0-9]*.txt"))
    av2 = sorted((tr / "argoverse2").glob("[0-9]*.txt"))
    nus_train, nus_held = nus[:700:7], [nus[p] for p in (703, 741, 802)]
    av2_train, av2_held = av2[:120:2], [av2[p] for p in (125, 131, 144)]
    def scene_slices(groups: list) -> None:  # one random slice of each file
        for prefix, files in groups:
            for f in files:
                poses = _traj(f)
                s = int(rng.integers(0, len(poses) - TRAIN_FRAMES))
                train.append(SequenceJob(f"{prefix}{f.stem}", "kitti", None, 0, poses[s : s + TRAIN_FRAMES]))

    scene_slices([("n", nus_train), ("a", av2_train)])
    if drives > 1:
        scene_slices([("n", nus[3:700:7]), ("a", av2[1:120:2])])
        kitti_slices("m", 0.5)  # halfway between the first slices
    if drives > 2:
        scene_slices([("n", nus[1:700:7]), ("n", nus[5:700:7]), ("b", av2[:120])])  # b: a log's second slice
        kitti_slices("q", 0.25)
        kitti_slices("r", 0.75)
    for i, j in enumerate(train):
        j.seed = sequence_seed(7, i)
    if busy_traffic:
        for j, f in zip(train, np.random.default_rng(2027).uniform(*BUSY_TRAFFIC, len(train)), strict=True):
            j.traffic_scale = float(f)
    if even_crossings:
        for j in train:
            j.crossings_per_km = EVEN_CROSSINGS_PER_KM
    if texture:
        for j, c in zip(train, np.random.default_rng(2028).uniform(*TEXTURE, len(train)), strict=True):
            j.texture = float(c)
    if streets:
        for j, u in zip(train, np.random.default_rng(2029).random(len(train)), strict=True):
            j.street = "street" if u < STREET_SHARE else "avenue"

    held: list[SequenceJob] = []
    k09, k10 = _traj(tr / "kitti" / "09.txt"), _traj(tr / "kitti" / "10.txt")
    held.append(SequenceJob("h_k09", "kitti", None, 0, k09[400 : 400 + HELD_FRAMES]))
    held.append(SequenceJob("h_k10", "kitti", None, 0, k10[100 : 100 + HELD_FRAMES]))
    for prefix, files in (("h_n", nus_held), ("h_a", av2_held)):
        for f in files:
            poses = _traj(f)
            if len(poses) >= HELD_FRAMES:
                held.append(SequenceJob(f"{prefix}{f.stem}", "kitti", None, 0, poses[:HELD_FRAMES]))
    for i, j in enumerate(held):
        j.seed = sequence_seed(99, i)
    sets = {"held-out": held}
    for tag, fs in (("narrow-fov", 1.4), ("wide-fov", 0.7)):
        sets[tag] = [SequenceJob(j.name, j.preset, j.frames, j.seed, j.trajectory, fs) for j in held]
    # Validation: drives like the held-out ones (two KITTI, three nuScenes) that neither the training
    # slices nor the held-out drives touch: other frames of KITTI 09 / 10, every 50th nuScenes scene
    # after the training range. Rows are compared here; the held-out figures are the test.
    val = [SequenceJob("v_k09", "kitti", None, 0, k09[1200 : 1200 + HELD_FRAMES]),
           SequenceJob("v_k10", "kitti", None, 0, k10[700 : 700 + HELD_FRAMES])]
    val += [SequenceJob(f"v_n{nus[p].stem}", "kitti", None, 0, _traj(nus[p])[:HELD_FRAMES]) for p in (710, 760, 810)]
    for i, j in enumerate(val):
        j.seed = sequence_seed(55, i)
    sets["validation"] = val
    if texture:
        # The held-out drives in the training worlds' look: the plain held-out world is also a
        # change of appearance (DIS reads 0.6-0.9 of its motion, nearly all of a textured world's).
        contrast = np.random.default_rng(2030).uniform(*TEXTURE, len(held))
        sets["held-out-texture"] = [dataclasses.replace(j, texture=float(c)) for j, c in zip(held, contrast, strict=True)]
    return train, held, sets


def youtube_jobs() -> list:
    """The training slices of :func:`recipe` again through the ``youtube`` preset's cameras: a
    field of view drawn from 50-110 deg, mounting height 1.1-2.2 m, pitch, roll and yaw of the
    mount, 16:9 frames (what dashcam videos look like); new worlds (their own seeds)."""
    from xvo.synth.generate import sequence_seed
    from xvo.synth.jobs import SequenceJob

    train, _, _ = recipe()
    return [SequenceJob(f"y{j.name}", "youtube", None, sequence_seed(8, i), j.trajectory) for i, j in enumerate(train)]


def render_youtube(out: Path, workers: int) -> tuple[Path, list[str]]:
    """Render (cached) :func:`youtube_jobs` into ``out/train-youtube``."""
    from xvo.synth.jobs import render_jobs

    root = out / "train-youtube"
    return root, render_jobs(youtube_jobs(), root, SCALE, workers=workers)


def render(out: Path, workers: int, drives: int = 1, busy_traffic: bool = False, even_crossings: bool = False,
           texture: bool = False, streets: bool = False) -> tuple[Path, list[str], dict[str, tuple[Path, list[str]]]]:
    from xvo.synth.jobs import render_jobs

    train, _, sets = recipe(drives, busy_traffic, even_crossings, texture, streets)
    t = time.perf_counter()
    train_root = out / (("train" if drives == 1 else f"train-x{drives}") + ("-busy" if busy_traffic else "")
                        + ("-crossings" if even_crossings else "") + ("-texture" if texture else "")
                        + ("-streets" if streets else ""))
    names = render_jobs(train, train_root, SCALE, workers=workers)
    roots = {}
    for tag, jobs in sets.items():
        roots[tag] = (out / tag, render_jobs(jobs, out / tag, SCALE, workers=workers))
    print(f"data ready in {time.perf_counter() - t:.0f} s: {len(names)} training sequences, "
          f"{sum(len(j) for j in sets.values())} test sequences", flush=True)
    return train_root, names, roots


# Model rows: (name, model preset, training settings). The same optimiser recipe for every row
# except ``small-paper``, which is the project's old setting (the paper's head and the demo's
# old optimiser: it collapses).
COMMON = {"optim": {"name": "adamw", "lr": 2e-3, "schedule": "cosine", "warmup_steps": 30, "grad_clip": 5.0,
                    "weight_decay": 1e-4},
          "batch_size": 32, "augment": {"crop_prob": 0.7, "crop_min": 0.7, "crop_max": 1.0, "flip_prob": 0.5},
          "unc_start_step": 100}
# The second camera turned by up to 1 deg of yaw and 0.3 deg of pitch in half the pairs (xvo.data.augment).
ROTATE = {**COMMON["augment"], "rotate_prob": 0.5, "rotate_yaw_deg": 1.0, "rotate_pitch_deg": 0.3}
# Flips only: every pair at the camera's own focal length (a crop is a zoom of up to 1 / 0.7).
NO_CROP = {**COMMON["augment"], "crop_prob": 0.0}
# The recipe's crops, each teaching rotation only (xvo.data.augment.AugmentConfig.crop_translation).
CROP_ROTATION = {**COMMON["augment"], "crop_translation": False}
# Each frame of half the pairs at its own exposure: gain and gamma each within +-10 %.
PHOTO = {**COMMON["augment"], "photo_prob": 0.5, "photo_gain": 0.1, "photo_gamma": 0.1}
# One frame twice, labelled no motion, in 10 % / 25 % of the pairs (xvo.data.augment): a floor of
# zero for what a network reads off the scene's appearance alone.
STILL = {**NO_CROP, "still_prob": 0.1}
STILL_PHOTO = {**STILL, **{k: PHOTO[k] for k in ("photo_prob", "photo_gain", "photo_gamma")}}
WEIGHT_DECAY = 0.05  # AdamW's decoupled decay, as vision transformers train (the recipe's: 1e-4)
PRETRAINED = {"init_encoder": "builtin", "freeze": ["encoder.stage1"],
              "optim": {**COMMON["optim"], "encoder_lr_scale": 0.3}}
# The lead row since 2026-12-22: pretrained encoder, no crops, weight decay 0.05, still pairs.
LEAD_STILL = {**COMMON, **PRETRAINED, "augment": STILL,
              "optim": {**PRETRAINED["optim"], "weight_decay": WEIGHT_DECAY}}
# The lead row plus the dense tasks at ten times the paper's flow weight (row -aux10 below).
LEAD_AUX10 = {**LEAD_STILL, "aux": ["flow", "depth"], "model_overrides": ["loss.lambda_f=0.1", "loss.lambda_d=1.0"]}


# The shipped recipe (benchmarks/default_model.py): half the pairs the exact flow, the other half DIS's
# rescaled to the exact gain, the upper scene's depth jittered, frames through their centred band.
RR_HJITTER_FIT = {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5, "exact_flow_use": "replace-rescale",
                  "flow_depth_jitter": 2.0,
                  "model_overrides": ["cnn.texture=true", "input_fit=crop", "test_time_mirror=true"]}


def aux10_with(*model_overrides: str) -> dict:
    """The -aux10 row's settings with more model overrides after its own."""
    return {**LEAD_AUX10, "model_overrides": [*LEAD_AUX10["model_overrides"], *model_overrides]}


# The -aux10 row with the log step-length term at weight 1.0 / 0.3 (rows -logstep, -logstep03 and variants).
LOGSTEP, LOGSTEP03 = aux10_with("loss.lambda_step=1.0"), aux10_with("loss.lambda_step=0.3")
# Fine-tuning a trained run (--init-run): the -aux10 row's optimiser at a quarter of its peak learning rate.
FINETUNE_OPTIM = {**LEAD_AUX10["optim"], "lr": LEAD_AUX10["optim"]["lr"] / 4}


ROWS = {
    "cnn": ("plain-cnn", COMMON),
    # The plain CNN on DIS optical flow at 96 x 320 (preset flow-cnn): flips only, and with crops
    # (each pair zoomed by up to 1 / 0.7: other focal lengths, for the calibration-free claim).
    "flow-cnn": ("flow-cnn", {**COMMON, "augment": NO_CROP}),
    "flow-cnn-crop": ("flow-cnn", COMMON),
    # Frames of another shape enter through their centred band of the input's aspect ratio
    # (input_fit: crop; square pixels, a 16:9 dashcam frame not squashed), flips only.
    "flow-cnn-fit": ("flow-cnn", {**COMMON, "augment": NO_CROP, "model_overrides": ["input_fit=crop"]}),
    # The world's exact flow instead of DIS's in all / half of the pairs (exact_flow_prob): DIS reads
    # 0.6-0.9 of the motion on the flat-coloured synthetic surfaces and nearly all of it on real texture.
    "flow-cnn-exact": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 1.0}),
    "flow-cnn-exact50": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5}),
    "flow-cnn-exact75": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.75}),
    # Faster training motion: every slice also as pairs two (and three) frames apart, a 10 Hz camera at
    # twice (three times) the speed. The slices' 95th percentile is 1.35 m a frame (13.5 m/s); highway
    # dashcams drive 20-30 m/s. Those pairs read DIS's flow when these rows were run (2026-12-20); since
    # 2026-12-25 the dataset composes their exact flow from the consecutive flows (the -gaps rows below).
    "flow-cnn-exact50-speed": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5, "strides": [1, 2]}),
    "flow-cnn-exact50-speed3": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5,
                                             "strides": [1, 2, 3]}),
    # DIS only, with the texture channel (cnn.texture: where flow can be trusted), faster pairs too;
    # meant for the textured training worlds (--texture).
    "flow-cnn-tex-speed": ("flow-cnn", {**COMMON, "augment": NO_CROP, "strides": [1, 2],
                                        "model_overrides": ["cnn.texture=true"]}),
    "flow-cnn-tex": ("flow-cnn", {**COMMON, "augment": NO_CROP, "model_overrides": ["cnn.texture=true"]}),
    # DIS's own flow in every pair, divided by the share of the exact motion it read there
    # (exact_flow_use: rescale): DIS-looking input with the right gain (DIS reads 0.8 of the synthetic
    # road's motion and nearly all of a real road's, so a network fitted to raw synthetic DIS reads
    # real roads 1.2x too fast; fitted to exact flow, it meets DIS's holes only on real frames).
    "flow-cnn-tex-rescale": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 1.0,
                                           "exact_flow_use": "rescale", "model_overrides": ["cnn.texture=true"]}),
    "flow-cnn-tex-exact50": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5,
                                          "model_overrides": ["cnn.texture=true"]}),
    # The shipped recipe in each precision (``precision: auto`` picks per machine): equal wall-clock
    # budgets on a CPU with native bf16, where a bf16 step is faster (docs/benchmarks.md, "bf16").
    "flow-cnn-tex-exact50-fp32": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5,
                                               "model_overrides": ["cnn.texture=true"], "precision": "float32"}),
    "flow-cnn-tex-exact50-bf16": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5,
                                               "model_overrides": ["cnn.texture=true"], "precision": "bf16"}),
    # The shipped recipe with LayerNorm in the head: the matrix-Fisher concentration no longer grows with
    # the features' scale (the entropy fell with the size of the turn: docs/benchmarks.md, "Uncertainty").
    "flow-cnn-tex-exact50-hnorm": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5,
                                                "model_overrides": ["cnn.texture=true", "head.norm=layer"]}),
    # ... and the translation's own uncertainty (head.translation_sigma): the matrix-Fisher entropy
    # describes the rotation only, and did not rank the translation errors.
    "flow-cnn-tex-exact50-hnorm-tsigma": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5,
                                                       "model_overrides": ["cnn.texture=true", "head.norm=layer",
                                                                           "head.translation_sigma=true"]}),
    # ... and the translation's flow above the horizon scaled by a random factor in [1/2, 2] per pair
    # (flow_depth_jitter): the upper scene's depth varies from street to street; the road's does not.
    "flow-cnn-tex-exact50-hjitter": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5,
                                                  "flow_depth_jitter": 2.0, "model_overrides": ["cnn.texture=true"]}),
    # ... with frames of another shape through their centred band of the input's aspect ratio (input_fit:
    # crop; the training frames are KITTI's shape, so only other videos change: a 16:9 dashcam frame is
    # no longer squashed to half its vertical focal length).
    "flow-cnn-tex-exact50-hjitter-fit": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5,
                                                      "flow_depth_jitter": 2.0,
                                                      "model_overrides": ["cnn.texture=true", "input_fit=crop"]}),
    # ... with the recipe's random crops (a zoom of up to 1 / 0.7 in 70 % of the pairs): other focal
    # lengths, for a network whose speed now comes from the road, whose flow scales with the focal length.
    "flow-cnn-tex-exact50-hjitter-crop": ("flow-cnn", {**COMMON, "exact_flow_prob": 0.5, "flow_depth_jitter": 2.0,
                                                       "model_overrides": ["cnn.texture=true"]}),
    # Half the pairs the exact flow, the other half DIS's rescaled to the exact gain (no pair reads DIS
    # at its synthetic shortfall, which the shipped model learned to make up for: fed DIS at the exact
    # gain on synthetic drives it reads 1.23x too far, as it reads real KITTI 07, 1.22x), with and
    # without the jitter above the horizon.
    "flow-cnn-tex-exact50-rr": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5,
                                             "exact_flow_use": "replace-rescale",
                                             "model_overrides": ["cnn.texture=true"]}),
    "flow-cnn-tex-exact50-rr-hjitter": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5,
                                                     "exact_flow_use": "replace-rescale", "flow_depth_jitter": 2.0,
                                                     "model_overrides": ["cnn.texture=true"]}),
    # ... with frames of another shape through their centred band (the shipped model since 2026-12-25).
    "flow-cnn-tex-exact50-rr-hjitter-fit": ("flow-cnn", RR_HJITTER_FIT),
    # ... with the recipe's random crops (other focal lengths: the crop's turns read 0.5x no rotation without).
    "flow-cnn-tex-exact50-rr-hjitter-fit-crop": ("flow-cnn", {**RR_HJITTER_FIT, "augment": COMMON["augment"]}),
    # ... every slice also as pairs two frames apart (and three), their exact flow the consecutive
    # flows composed: a 10 Hz camera at twice (three times) the speed. The slices' 95th percentile is
    # 1.34 m a frame; the shipped model reads KITTI 07 every 2nd / 4th frame (11 / 23 m/s) at scale 0.77 / 0.47.
    "flow-cnn-tex-exact50-rr-hjitter-fit-gaps12": ("flow-cnn", {**RR_HJITTER_FIT, "strides": [1, 2]}),
    "flow-cnn-tex-exact50-rr-hjitter-fit-gaps123": ("flow-cnn", {**RR_HJITTER_FIT, "strides": [1, 2, 3]}),
    # ... DIS's rescaled flow with a gain per row (the near road's shortfall made up where it is)
    "flow-cnn-tex-exact50-rr-hjitter-fit-rows": ("flow-cnn", {**RR_HJITTER_FIT, "dis_gain_by_row": True}),
    # ... crops teaching rotation only (augment.crop_translation: false): the lens a crop adds is
    # read off the rotation field; translation is learned at the camera's own focal length.
    "flow-cnn-tex-exact50-rr-hjitter-fit-croprot": ("flow-cnn", {**RR_HJITTER_FIT, "augment": CROP_ROTATION}),
    # ... the same through crops of 0.5-1 (lenses of up to 2x the focal length)
    "flow-cnn-tex-exact50-rr-hjitter-fit-croprot-wide": ("flow-cnn", {**RR_HJITTER_FIT, "augment": {
        **CROP_ROTATION, "crop_min": 0.5}}),
    "flow-cnn-fit-exact": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 1.0,
                                        "model_overrides": ["input_fit=crop"]}),
    "flow-cnn-fit-exact50": ("flow-cnn", {**COMMON, "augment": NO_CROP, "exact_flow_prob": 0.5,
                                          "model_overrides": ["input_fit=crop"]}),
    "xvo": ("small", {**COMMON, **PRETRAINED}),
    "xvo-end-to-end": ("small", {**COMMON, **PRETRAINED, "freeze": []}),
    "xvo-tanh-head": ("small-paper", {**COMMON, **PRETRAINED}),
    "xvo-scratch": ("small", COMMON),
    "xvo-frozen-encoder": ("small", {**COMMON, **PRETRAINED, "freeze": ["encoder"]}),
    "xvo-down": ("small", {**COMMON, **PRETRAINED, "model_overrides": ["transformer.patch=[8,8]", "transformer.width=256"]}),
    "xvo-down-e2e": ("small", {**COMMON, **PRETRAINED, "freeze": [],
                              "model_overrides": ["transformer.patch=[8,8]", "transformer.width=256"]}),
    "xvo-no-stem": ("small", {**COMMON, **PRETRAINED, "model_overrides": ["pair_stem=[]"]}),
    "xvo-light-stem": ("small", {**COMMON, **PRETRAINED, "model_overrides": ["pair_stem=[16,32]"]}),
    "xvo-b16": ("small", {**COMMON, **PRETRAINED, "batch_size": 16}),
    "cnn-rot": ("plain-cnn", {**COMMON, "augment": ROTATE}),
    "xvo-b16-rot": ("small", {**COMMON, **PRETRAINED, "batch_size": 16, "augment": ROTATE}),
    "cnn-no-crop": ("plain-cnn", {**COMMON, "augment": NO_CROP}),
    "xvo-no-crop": ("small", {**COMMON, **PRETRAINED, "augment": NO_CROP}),
    "cnn-photo": ("plain-cnn", {**COMMON, "augment": PHOTO}),
    "xvo-photo": ("small", {**COMMON, **PRETRAINED, "augment": PHOTO}),
    "xvo-no-crop-photo": ("small", {**COMMON, **PRETRAINED, "augment": {**PHOTO, "crop_prob": 0.0}}),
    "xvo-no-crop-rot": ("small", {**COMMON, **PRETRAINED, "augment": {**ROTATE, "crop_prob": 0.0}}),
    "xvo-no-crop-wd": ("small", {**COMMON, **PRETRAINED, "augment": NO_CROP,
                                  "optim": {**PRETRAINED["optim"], "weight_decay": WEIGHT_DECAY}}),
    "xvo-no-crop-wd-still": ("small", LEAD_STILL),
    "xvo-no-crop-wd-still2": ("small", {**LEAD_STILL, "augment": {**STILL, "still_prob": 0.25}}),
    # The lead row plus the paper's dense auxiliary tasks on the synthetic world's exact labels:
    # optical flow (what moved where) and log depth (how far, in metres: the scene's metric scale).
    # Depth's weight raised to 0.1: once training settles each term is about a twentieth of the
    # pose loss (flow ~1.3 px^2 x 0.01, log-depth ~0.13 x 0.1, against ~0.25).
    "xvo-no-crop-wd-still-aux": ("small", {**LEAD_STILL, "aux": ["flow", "depth"],
                                           "model_overrides": ["loss.lambda_d=0.1"]}),
    # Ten times both weights: each dense term about half the pose loss.
    "xvo-no-crop-wd-still-aux10": ("small", LEAD_AUX10),
    # The -aux10 row with reversed pairs (xvo.data.augment): the frames swapped, the motion inverted,
    # in half / a fifth of the pairs. Half makes the expected label of any appearance exactly zero.
    "xvo-no-crop-wd-still-aux10-rev": ("small", {**LEAD_AUX10, "augment": {**STILL, "reverse_prob": 0.5}}),
    "xvo-no-crop-wd-still-aux10-rev20": ("small", {**LEAD_AUX10, "augment": {**STILL, "reverse_prob": 0.2}}),
    # The -aux10 row at the rendered frames' own width (96 x 320 instead of 96 x 160: half the
    # horizontal squeeze, twice the tokens, about 2.2x the cost of a step).
    "xvo-no-crop-wd-still-aux10-320": ("small", aux10_with("input_size=[96,320]")),
    # The -aux10 row drawing its pairs with even step lengths (train.speed_balance: every 0.1 m
    # bin alike): creeping and fast pairs more often, cruising ones less.
    "xvo-no-crop-wd-still-aux10-bal": ("small", {**LEAD_AUX10, "speed_balance": 1.0}),
    # The -aux10 row plus the log step-length term (loss.lambda_step): errors relative to the step,
    # aimed at the creeping pairs whose absolute errors the pose term lets drift to the mean.
    "xvo-no-crop-wd-still-aux10-logstep": ("small", LOGSTEP),
    "xvo-no-crop-wd-still-aux10-logstep03": ("small", LOGSTEP03),
    # The log step-length rows with exposure jitter too: each frame of half the pairs at its own
    # gain and gamma, so that a brightness change between the frames is not read as motion (the
    # creeping drive 0703 reads 0.25 m off a 3 % brighter copy of a standing frame).
    "xvo-no-crop-wd-still-aux10-logstep-photo": ("small", {**LOGSTEP, "augment": STILL_PHOTO}),
    "xvo-no-crop-wd-still-aux10-logstep03-photo": ("small", {**LOGSTEP03, "augment": STILL_PHOTO}),
    # Fine-tuning rows, meant for --init-run (a trained run's weights): the -aux10 row's settings at a
    # quarter of its peak learning rate, without and with the log step-length term at 0.3.
    "xvo-no-crop-wd-still-aux10-ft": ("small", {**LEAD_AUX10, "optim": FINETUNE_OPTIM}),
    "xvo-no-crop-wd-still-aux10-logstep03-ft": ("small", {**LOGSTEP03, "optim": FINETUNE_OPTIM}),
    "cnn-still": ("plain-cnn", {**COMMON, "augment": {**COMMON["augment"], "still_prob": 0.1}}),
    "xvo-no-crop-wd2": ("small", {**COMMON, **PRETRAINED, "augment": NO_CROP,
                                   "optim": {**PRETRAINED["optim"], "weight_decay": 4 * WEIGHT_DECAY}}),
    "xvo-wd": ("small", {**COMMON, **PRETRAINED, "optim": {**PRETRAINED["optim"], "weight_decay": WEIGHT_DECAY}}),
    "cnn-wd": ("plain-cnn", {**COMMON, "optim": {**COMMON["optim"], "weight_decay": WEIGHT_DECAY}}),
    "xvo-vit": ("small", {**COMMON, **PRETRAINED, "model_overrides": ["transformer.kind=vit"]}),
    "small-paper": ("small-paper", {"optim": {"name": "adamw", "lr": 3e-4, "lr_decay": 1.0, "grad_clip": 5.0},
                                    "batch_size": 8, "augment": {"crop_prob": 0.7}}),
}


def row_config(row: str, root: Path, names: list[str], extra: list[tuple[Path, list[str]]] = ()) -> dict:
    """The TrainConfig fields of ``row``: its model preset, its settings and its data (the training
    sequences under ``root`` plus ``extra``, once per frame gap of the row's ``strides``)."""
    preset, settings = ROWS[row]
    settings = dict(settings)
    strides = settings.pop("strides", [1])
    data = [{"root": str(r), "seqs": n, "stride": k} for k in strides for r, n in [(root, names), *extra]]
    return {"model": preset, "data": data, **settings}


def train_row(row: str, root: Path, names: list[str], budget: float, out: Path, workers: int, seed: int = 0,
              snapshots: int = 6, init: Path | None = None, extra: list[tuple[Path, list[str]]] = (),
              steps: int | None = None) -> Path:
    """Train ``row`` for ``budget`` seconds, or for ``steps`` steps when given (a count that other
    work on the machine does not shorten; ``budget`` then only spaces the snapshots)."""
    from xvo.config import from_dict
    from xvo.train.config import TrainConfig
    from xvo.train.trainer import train

    cfg = from_dict(TrainConfig, {**row_config(row, root, names, extra), "name": f"bench-{row}", "out": str(out),
                                  "epochs": 100000, "workers": workers, "log_every": 10,
                                  **({"max_steps": steps} if steps else {"time_budget_s": budget}),
                                  "ckpt_every": 200, "keep_every_s": budget / snapshots, "seed": seed,
                                  **({"init": str(init)} if init else {})},
                   where=row)
    res = train(cfg)
    print(f"[{row} seed {seed}] {res.steps} steps; collapsed: {res.health['collapse'] is not None}", flush=True)
    return res.model_path


def kitti07_frames() -> tuple[list[np.ndarray], np.ndarray]:
    """The 160 real KITTI 07 frames (grey -> RGB) and their ground-truth poses (benchmarks/real.py's)."""
    import real

    frames, gt, _ = real.kitti07()
    return frames, gt


def evaluate_model(model, sets: dict[str, tuple[Path, list[str]]], train_rel: np.ndarray, mirror: bool = False,
                   only: set[str] | None = None) -> dict:
    """Per test set: pair errors of the model and of the constant baseline, t_rel / r_rel / ATE
    (``mirror``: each pair's prediction averaged with its mirrored pair's, ``xvo run --mirror``;
    ``only``: these test sets, ``real-kitti07`` among them, instead of all)."""
    from xvo.eval import evaluate
    from xvo.eval.pairs import constant_prediction, pair_errors
    from xvo.geometry import integrate_relative, relative_poses
    from xvo.infer import predict_frames, predict_sequence
    from xvo.layout import read_sequence

    out = {}
    tests = {tag: [(read_sequence(r, n).poses, lambda r=r, n=n: predict_sequence(model, r, n, mirror=mirror).poses)
                   for n in names] for tag, (r, names) in sets.items() if only is None or tag in only}
    if (SHARED / "real" / "kitti07").is_dir() and (only is None or "real-kitti07" in only):
        frames, gt = kitti07_frames()
        tests["real-kitti07"] = [(gt, lambda f=frames: predict_frames(model, f, mirror=mirror).poses)]
    for tag, items in tests.items():
        gts, preds = {}, {}
        for k, (gt, predict) in enumerate(items):
            gts[f"{k:02d}"], preds[f"{k:02d}"] = gt, predict()
        g_rel = np.concatenate([relative_poses(g) for g in gts.values()])
        p_rel = np.concatenate([relative_poses(p) for p in preds.values()])
        m = evaluate(gts, preds, align="none", protocol="xvo")["mean"]
        const = {k: integrate_relative(constant_prediction(train_rel, len(g) - 1)) for k, g in gts.items()}
        cm = evaluate(gts, const, align="none", protocol="xvo")["mean"]
        out[tag] = {"model": {**pair_errors(p_rel, g_rel), **_traj_metrics(m)},
                    "constant": {**pair_errors(constant_prediction(train_rel, len(g_rel)), g_rel), **_traj_metrics(cm)}}
    return out


def _traj_metrics(m: dict) -> dict:
    return {k: m.get(k) for k in ("t_rel", "r_rel", "ate")}


def curve(run: Path, sets: dict, train_rel: np.ndarray, pairs_per_seq: int = 100) -> list[dict]:
    """Held-out per-pair errors of every kept snapshot (first ``pairs_per_seq`` pairs of each sequence)."""
    from xvo.eval.pairs import pair_errors
    from xvo.geometry import relative_poses
    from xvo.infer import predict_frames, read_frames, sequence_frames
    from xvo.layout import read_sequence
    from xvo.model import load_model
    from xvo.model.checkpoint import read_sidecar

    root, names = sets["held-out"]
    gts, frames = [], []
    for n in names:
        files, _ = sequence_frames(root, n)
        frames.append(list(read_frames(files[: pairs_per_seq + 1])))
        gts.append(relative_poses(read_sequence(root, n).poses[: pairs_per_seq + 1]))
    points = []
    for snap in sorted(run.glob("step_*.safetensors")) + [run / "model.safetensors"]:
        model = load_model(snap).eval()
        pred = np.concatenate([predict_frames(model, f, batch_size=32).relative for f in frames])
        info = read_sidecar(snap).get("training", {})
        points.append({"trained_s": info.get("trained_s"), "step": info.get("global_step"),
                       **pair_errors(pred, np.concatenate(gts))})
    return points


def plot_curves(results: dict, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 3.6))
    FigureCanvasAgg(fig)
    keys = (("trans_err", "translation error / pair (m)"), ("step_err", "step-length error"),
            ("yaw_err", "yaw error / pair (deg)"))
    axes = fig.subplots(1, 3)
    for ax, (k, label) in zip(axes, keys, strict=True):
        for row, runs in results["seeds"].items():  # the first seed's curve of each model
            pts = [p for p in runs[0].get("curve", []) if p["trained_s"] is not None]
            if pts:
                ax.plot([p["trained_s"] for p in pts], [p[k] for p in pts], marker="o", label=row)
        const = next(iter(results["seeds"].values()))[0]["eval"]["held-out"]["constant"][k]
        ax.axhline(const, color="k", ls="--", lw=1, label="constant motion")
        ax.set_xlabel("training time (s, one core per model)")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Learning benchmark: held-out synthetic drives (first 100 pairs of each)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def run_name(row: str, tag: str, seed: int) -> str:
    """Folder / record name of one training run (seed 0 keeps the name of single-seed runs)."""
    return f"{row}{tag}" + (f"-s{seed}" if seed else "")


def markdown(results: dict) -> str:
    """One line per model and test set: the seeds' mean (+- their std when there are several)."""
    lines = ["| model | seeds | test set | trans. err (m) | step err (%) | yaw err (deg) | t_rel (%) | r_rel (deg/100 m) | ATE (m) |",
             "|---|---|---|---|---|---|---|---|---|"]
    keys = (("trans_err", 1, 3), ("step_err", 100, 1), ("yaw_err", 1, 3), ("t_rel", 1, 2), ("r_rel", 1, 2), ("ate", 1, 2))

    def cell(records: list[dict], key: str, mult: float, nd: int) -> str:
        vals = [mult * r[key] for r in records if r.get(key) is not None]
        if not vals:
            return "-"
        return f"{np.mean(vals):.{nd}f}" + (f" +- {np.std(vals):.{nd}f}" if len(vals) > 1 else "")

    with_baseline: set[str] = set()  # the constant baseline once per test set, under its first row
    for row, runs in results["seeds"].items():
        for tag in dict.fromkeys(t for r in runs for t in r["eval"]):  # every test set, in order
            have = [r for r in runs if tag in r["eval"]]  # rows from before a set was added lack it
            for who in (["model"] + (["constant"] if tag not in with_baseline else [])):
                recs = [r["eval"][tag][who] for r in (have if who == "model" else have[:1])]  # one baseline
                name, n = (row, str(len(have))) if who == "model" else ("constant motion", "-")
                lines.append(f"| {name} | {n} | {tag} | " + " | ".join(cell(recs, *k) for k in keys) + " |")
            mirrored = [r["eval_mirror"][tag]["model"] for r in runs if tag in r.get("eval_mirror", {})]
            if mirrored:  # the same runs, each pair averaged with its mirror (xvo run --mirror)
                lines.append(f"| {row} + mirror | {len(mirrored)} | {tag} | "
                             + " | ".join(cell(mirrored, *k) for k in keys) + " |")
            with_baseline.add(tag)
    return "\n".join(lines)


def init_weights(out: Path, run: str | None) -> Path | None:
    """The weights of ``runs/<run>/`` that ``--init-run`` starts from (None without it)."""
    if run is None:
        return None
    path = out / "runs" / run / "model.safetensors"
    if not (path.is_file() and (path.parent / "summary.json").is_file()):
        raise SystemExit(f"--init-run {run}: {path} (and its summary.json) not found; train that run first")
    return path


def run_row(row: str, seed: int, args, root: Path, names: list[str], sets: dict, train_rel: np.ndarray) -> dict:
    """Train one row with one seed for the budget, evaluate it, write ``rows/<run_name>.json``."""
    import torch

    from xvo.fileio import write_json_atomic
    from xvo.model import load_model

    out = Path(args.out)
    run = out / "runs" / run_name(row, args.tag, seed)
    t = time.perf_counter()
    init = init_weights(out, args.init_run)
    extra = [render_youtube(out / "data", 1)] if args.cameras == "mixed" else []
    model_path = train_row(row, root, names, args.budget, run, args.workers, seed, init=init, extra=extra,
                           steps=args.steps)
    summary = json.loads((run / "summary.json").read_text())
    model = load_model(model_path).eval()
    ev = evaluate_model(model, sets, train_rel)
    ev_mirror = evaluate_model(model, sets, train_rel, mirror=True)
    rec = {"preset": ROWS[row][0], "settings": ROWS[row][1], "seed": seed, "steps": summary["steps"],
           "recipe": {"drives": args.drives, "busy_traffic": args.busy_traffic, "cameras": args.cameras,
                      "even_crossings": args.even_crossings, "texture": args.texture, "streets": args.streets,
                      "train_root": str(root)},
           "trained_s": summary["trained_s"], "threads": torch.get_num_threads(),
           "pairs_seen": summary["steps"] * ROWS[row][1].get("batch_size", 6),
           "collapsed": summary["collapsed"], "health": summary["health"]["last"],
           "parameters": sum(p.numel() for p in model.parameters()), "eval": ev, "eval_mirror": ev_mirror,
           "curve": curve(run, sets, train_rel), "real": real_benchmark(model, out)}
    if init:
        first = json.loads((init.parent / "summary.json").read_text())
        rec["init"] = {"run": args.init_run, "steps": first["steps"], "trained_s": first["trained_s"]}
    write_json_atomic(out / "rows" / f"{run_name(row, args.tag, seed)}.json", rec, allow_nan=False)
    print(f"[{row} seed {seed}] done in {time.perf_counter() - t:.0f} s", flush=True)
    print_figures(rec)
    return rec


def real_benchmark(model, out: Path) -> dict:
    """benchmarks/real.py's figures of ``model`` (real KITTI 07, its crop, the dashcam videos'
    speeds, decoded once into ``out/dashcam``); {} without ../shared/data/real."""
    import real

    if not real.KITTI07.is_dir():
        return {}
    dashcam = real.decode_dashcam(out / "dashcam") if real.DASHCAM.is_dir() else None
    return real.evaluate(model, dashcam=dashcam)


def print_figures(rec: dict) -> None:
    """One line per test set (and per test set with ``--mirror``): the model against constant motion."""
    for tag, e in [*rec["eval"].items(), *((f"{t}+mirror", e) for t, e in rec["eval_mirror"].items())]:
        m, c = e["model"], e["constant"]
        print(f"  {tag:20s} trans {m['trans_err']:.3f} m (const {c['trans_err']:.3f}), "
              f"step {100 * m['step_err']:.1f} % ({100 * c['step_err']:.1f}), yaw {m['yaw_err']:.3f} deg "
              f"({c['yaw_err']:.3f}), t_rel {m['t_rel']}", flush=True)
    for tag in ("kitti07", "kitti07-crop", "kitti07-gap2", "kitti07-gap4"):
        f = rec.get("real", {}).get(tag)
        if f:
            print(f"  real {tag:15s} trans {f['trans_err']:.3f} m ({f['trans_ratio']:.2f}x const), step "
                  f"{100 * f['step_err']:.1f} %, scale {f['scale']:.2f}, yaw {f['yaw_err']:.3f} deg "
                  f"({f['yaw_ratio']:.3f}x no rotation)", flush=True)


def average_row(name: str, members: list[str], out: Path, sets: dict, train_rel: np.ndarray) -> dict:
    """Average the weights of trained runs (a model soup) into ``runs/<name>/``, evaluate it like a
    trained row, write ``rows/<name>.json``. The soup's summary counts every member's steps and
    seconds, so ``--init-run <name>`` starts a fine-tune from it with the full cost on record."""
    from xvo.fileio import write_json_atomic
    from xvo.model import load_model
    from xvo.model.checkpoint import average_checkpoints

    recs, sums = [], []
    for m in members:
        f, s = out / "rows" / f"{m}.json", out / "runs" / m / "summary.json"
        if not (f.is_file() and s.is_file()):
            raise SystemExit(f"--average {m}: {f} or {s} not found; train that run first")
        recs.append(json.loads(f.read_text()))
        sums.append(json.loads(s.read_text()))
    run = out / "runs" / name
    weights = average_checkpoints([out / "runs" / m / "model.safetensors" for m in members],
                                  run / "model.safetensors")
    # Members that started from another run carry its cost once (they share the start).
    starts = {r["init"]["run"]: r["init"] for r in recs if r.get("init")}
    steps = sum(s["steps"] for s in sums) + sum(i["steps"] for i in starts.values())
    seconds = sum(s["trained_s"] for s in sums) + sum(i["trained_s"] for i in starts.values())
    write_json_atomic(run / "summary.json", {"name": name, "steps": steps, "trained_s": seconds, "averaged_from": members,
                                      "starts": sorted(starts), "collapsed": False}, allow_nan=False)
    model = load_model(weights).eval()
    rec = {"preset": recs[0]["preset"], "settings": recs[0]["settings"], "seed": None, "steps": steps,
           "recipe": recs[0]["recipe"], "trained_s": seconds, "averaged_from": members, "starts": sorted(starts),
           "parameters": sum(p.numel() for p in model.parameters()),
           "eval": evaluate_model(model, sets, train_rel), "eval_mirror": evaluate_model(model, sets, train_rel, True),
           "curve": [], "real": real_benchmark(model, out)}
    write_json_atomic(out / "rows" / f"{name}.json", rec, allow_nan=False)
    print_figures(rec)
    return rec


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "out" / "bench-learning"))
    ap.add_argument("--workers", type=int, default=1, help="rendering / loading processes per row")
    ap.add_argument("--budget", type=float, default=600.0, help="training seconds per model (default 600)")
    ap.add_argument("--steps", type=int, default=None,
                    help="train every model for this many steps instead of --budget seconds (a fair comparison "
                         "on a loaded machine; the shipped model is trained so, benchmarks/default_model.py)")
    ap.add_argument("--models", nargs="+", default=["xvo", "cnn"], choices=sorted(ROWS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0],
                    help="training seeds, one run each (default 0); the report gives their mean +- std")
    ap.add_argument("--jobs", type=int, default=2,
                    help="rows trained at once, one core (torch thread) each (default 2: side by side)")
    ap.add_argument("--tag", default="", help="suffix of the run folders and results (several budgets side by side)")
    ap.add_argument("--drives", type=int, default=1, choices=(1, 2, 4),
                    help="training drives: 1 the fixed recipe (289 slices), 2 or 4 times as many (give it its own --tag)")
    ap.add_argument("--busy-traffic", action="store_true",
                    help=f"training slices with {BUSY_TRAFFIC[0]:g}-{BUSY_TRAFFIC[1]:g}x the moving traffic (its own --tag)")
    ap.add_argument("--even-crossings", action="store_true",
                    help=f"training worlds with {EVEN_CROSSINGS_PER_KM:g} intersections per km at any length, so that "
                         "slow slices see them too (its own --tag)")
    ap.add_argument("--init-run", metavar="RUN",
                    help="start every row from the weights of runs/RUN/ (a finished run of this benchmark): "
                         "fine-tuning, the figures count both budgets (give it its own --tag)")
    ap.add_argument("--average", nargs="+", metavar=("NAME", "RUN"),
                    help="average the weights of trained runs RUN ... (rows/<RUN>.json; fine-tunes of one start) "
                         "into runs/NAME and evaluate the soup as a row")
    ap.add_argument("--texture", action="store_true",
                    help=f"training worlds with fine surface detail of contrast {TEXTURE[0]:g}-{TEXTURE[1]:g} "
                         "(SceneSettings.texture), so that DIS reads their motion as it reads real frames (its own --tag)")
    ap.add_argument("--streets", action="store_true",
                    help=f"{STREET_SHARE:.0%} of the training worlds residential streets (one lane each way, parking on "
                         "both sides) instead of avenues (its own data folder; give it its own --tag)")
    ap.add_argument("--cameras", choices=("kitti", "mixed"), default="kitti",
                    help="mixed: train on the kitti-camera slices and the same slices through the youtube preset's "
                         "random dashcam cameras (train-youtube; give it its own --tag)")
    ap.add_argument("--render-only", action="store_true")
    ap.add_argument("--report-only", action="store_true", help="only collect rows/*.json into the report")
    ap.add_argument("--add-missing", "--add-mirror", dest="add_missing", action="store_true",
                    help="evaluate the trained runs of --models / --seeds on what their rows lack: a test set added "
                         "since (validation), the mirror-averaged evaluation")
    ap.add_argument("--no-report", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if not (SHARED / "trajectories").is_dir():
        print(f"skipped: {SHARED} (real trajectories) is absent", file=sys.stderr)
        return 0
    import subprocess

    import torch

    from xvo.fileio import write_json_atomic
    from xvo.geometry import relative_poses
    from xvo.layout import read_sequence

    out = Path(args.out)
    if args.average is not None and len(args.average) < 3:
        ap.error("--average needs a name and at least two runs")
    if not (args.report_only or args.add_missing):
        init_weights(out, args.init_run)  # a missing run fails here, before rendering or any row
    root, names, sets = render(out / "data", max(args.workers, 2), args.drives, args.busy_traffic,
                               args.even_crossings, args.texture, args.streets)
    if args.cameras == "mixed":
        render_youtube(out / "data", max(args.workers, 2))
    if args.render_only:
        return 0
    train_rel = np.concatenate([relative_poses(read_sequence(root, n).poses) for n in names])
    if args.average:
        average_row(args.average[0], args.average[1:], out, sets, train_rel)
        return 0
    if args.add_missing:
        from xvo.model import load_model

        every = {*sets, "real-kitti07"}
        for row in args.models:
            for seed in args.seeds:
                f = out / "rows" / f"{run_name(row, args.tag, seed)}.json"
                rec = json.loads(f.read_text()) if f.is_file() else None
                if rec is None:
                    continue
                model = None
                for key, mirror in (("eval", False), ("eval_mirror", True)):
                    missing = every - set(rec.get(key, {}))
                    if missing:
                        if model is None:
                            model = load_model(
                                out / "runs" / run_name(row, args.tag, seed) / "model.safetensors").eval()
                        rec[key] = {**rec.get(key, {}), **evaluate_model(model, sets, train_rel, mirror, missing)}
                        write_json_atomic(f, rec, allow_nan=False)
                        print(f"[{row} seed {seed}] {key}: {', '.join(sorted(missing))} added", flush=True)
    elif not args.report_only:
        import real

        if real.DASHCAM.is_dir():  # decoded once here, not by rows finishing side by side
            real.decode_dashcam(out / "dashcam")
        runs = [(row, seed) for seed in args.seeds for row in args.models]
        if args.jobs > 1 and len(runs) > 1:
            # One process per run, one torch thread each, the runs side by side on the cores.
            env = {**os.environ, "OMP_NUM_THREADS": "1"}
            base = [sys.executable, __file__, "--out", args.out, "--budget", str(args.budget), f"--tag={args.tag}",
                    *(["--steps", str(args.steps)] if args.steps else []),
                    "--workers", str(args.workers), "--jobs", "1", "--drives", str(args.drives),
                    *(["--busy-traffic"] if args.busy_traffic else []),
                    *(["--even-crossings"] if args.even_crossings else []), "--cameras", args.cameras,
                    *(["--texture"] if args.texture else []), *(["--streets"] if args.streets else []),
                    *(["--init-run", args.init_run] if args.init_run else [])]
            pending = list(runs)
            running: list[subprocess.Popen] = []
            while pending or running:
                while pending and len(running) < args.jobs:
                    row, seed = pending.pop(0)
                    running.append(subprocess.Popen([*base, "--models", row, "--seeds", str(seed), "--no-report"],
                                                    env=env))
                time.sleep(2)
                for p in [p for p in running if p.poll() is not None]:
                    running.remove(p)
                    if p.returncode:
                        raise SystemExit(f"a benchmark row failed (exit {p.returncode}): {p.args}")
        else:
            for row, seed in runs:
                run_row(row, seed, args, root, names, sets, train_rel)
    if args.no_report:
        return 0
    seeds: dict[str, list[dict]] = {}
    for row in ROWS:
        for seed in args.seeds:
            f = out / "rows" / f"{run_name(row, args.tag, seed)}.json"
            if f.is_file():
                seeds.setdefault(row, []).append(json.loads(f.read_text()))
    results = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                          f"torch {torch.__version__}",
               "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "budget_s": args.budget,
               "train_pairs": int(len(train_rel)), "seeds": seeds}
    write_json_atomic(out / f"results{args.tag}.json", results, allow_nan=False)
    if seeds:
        plot_curves(results, out / f"learning{args.tag}.png")
        (out / f"results{args.tag}.md").write_text(markdown(results) + "\n")
        print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
