"""The synthetic driving world (``xvo synth``): procedural road scenes rendered by analytic ray
casting in torch, with exact depth, forward flow, moving-object masks, poses and engine/road
audio, written in the common layout (docs/layout.md).

Quick use (4 tiny frames in well under a second of rendering)::

    from xvo.synth import generate_sequence
    generate_sequence("kitti", frames=4, scale=0.1, seed=0, out_root="data", seq_name="00")

In memory: ``scene = build_scene("nuscenes", 10, 0.25, seed=3)``; ``scene.renderer.render(i)``
returns a :class:`~xvo.synth.render.Frame` (linear image, depth, flow, mask as tensors).
"""

from .generate import (
    Scene,
    build_scene,
    generate,
    generate_sequence,
    is_complete,
    load_trajectory,
    scene_audio,
    sequence_seed,
)
from .presets import PRESETS, Preset, get_preset

__all__ = [
    "PRESETS", "Preset", "Scene", "build_scene", "generate", "generate_sequence", "get_preset",
    "is_complete", "load_trajectory", "scene_audio", "sequence_seed",
]
