"""What every pose network of the package shares: its outputs, the inference interface, the
registry of architectures, the factory and the one checked loader.

Two sibling architectures derive from :class:`PoseNetwork` and register under the name a
:class:`~xvo.model.config.ModelConfig` gives in ``architecture``: ``xvo`` (the XVO network,
:mod:`xvo.model.xvo`) and ``plain-cnn`` (the peer, on frames or on DIS flow,
:mod:`xvo.model.peer`). :func:`build_model` builds the one a config names; :func:`load_model`
loads a checkpoint of either. Training and inference use only the interface defined here.

>>> import torch
>>> from xvo.model import build_model, model_config
>>> net = build_model(model_config("plain-cnn")).eval()
>>> type(net).__name__, tuple(net(torch.rand(2, 6, 96, 160)).pose.shape)
('PlainCNN', (2, 6))
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn as nn

from ..errors import InputError
from .checkpoint import checkpoint_paths, config_diff, load_weights, read_sidecar, save_model
from .config import ModelConfig, config_from_dict
from .frames import as_frames, resize_frames


@dataclass
class XVOOutput:
    """Network outputs, batch first. Auxiliary fields are ``None`` where the task is off."""

    pose: torch.Tensor
    """(B, 6) raw regression: translation (m), Euler angles in ``config.euler_unit``."""
    fisher: torch.Tensor
    """(B, 3, 3) matrix-Fisher parameter A of the rotation."""
    euler_unit: str = "deg"
    pose_scale: torch.Tensor | None = None
    """(6,) label std of a standardising head: the VO loss is computed on z-scores."""
    seg: torch.Tensor | None = None
    """(B, 2, h, w) dynamic-object probability per input frame."""
    flow: torch.Tensor | None = None
    """(B, 2, h, w) forward flow in pixels of the decoder output grid."""
    depth: torch.Tensor | None = None
    """(B, 2, h, w) log depth (metres) per input frame."""
    audio: torch.Tensor | None = None
    """(B, 2, L) stereo waveform."""
    translation_log_sigma: torch.Tensor | None = None
    """(B,) log of the translation's std in metres (``head.translation_sigma``)."""

    @property
    def translation(self) -> torch.Tensor:
        """(B, 3) metres, camera frame of frame 1 (x right, y down, z forward)."""
        return self.pose[:, :3]

    @property
    def euler(self) -> torch.Tensor:
        """(B, 3) Euler angles (x, y, z) in degrees, R = Rz @ Ry @ Rx."""
        e = self.pose[:, 3:]
        return e if self.euler_unit == "deg" else e * (180.0 / math.pi)


@dataclass
class PairPrediction:
    """One prediction (arrays, float64) or a batch of them (leading axis N) from :meth:`PoseNetwork.predict_pairs`."""

    pose: np.ndarray
    """(4, 4) / (N, 4, 4) relative pose T_rel = inv(T_1) @ T_2: frame 2 in frame-1 coordinates."""
    translation: np.ndarray
    """(3,) / (N, 3) metres."""
    euler: np.ndarray
    """(3,) / (N, 3) degrees (x, y, z), R = Rz @ Ry @ Rx."""
    fisher: np.ndarray
    """(3, 3) / (N, 3, 3) matrix-Fisher A."""
    entropy: np.ndarray
    """() / (N,) nats, relative to the uniform distribution on SO(3) (0 = no information)."""
    spread: np.ndarray
    """(3,) / (N, 3) per-axis angular spread in degrees."""
    aux: dict[str, np.ndarray] = field(default_factory=dict)
    """Auxiliary outputs (``seg``, ``flow``, ``depth``, ``audio``) when requested."""
    translation_sigma: np.ndarray | None = None
    """() / (N,) metres: the std of the translation error the model expects (None: a model without
    ``head.translation_sigma``)."""

    def __getitem__(self, i: int) -> PairPrediction:
        sigma = None if self.translation_sigma is None else self.translation_sigma[i]
        return PairPrediction(self.pose[i], self.translation[i], self.euler[i], self.fisher[i],
                              self.entropy[i], self.spread[i], {k: v[i] for k, v in self.aux.items()}, sigma)

    def __len__(self) -> int:
        return 1 if self.pose.ndim == 2 else len(self.pose)


_ARCHITECTURES: dict[str, type[PoseNetwork]] = {}


class PoseNetwork(nn.Module):
    """Base of the package's pose networks: a pair of frames in, relative pose and its
    matrix-Fisher uncertainty out (:class:`XVOOutput`), plus NumPy inference.

    A subclass names its architecture (``class XVO(PoseNetwork, architecture="xvo")``), builds
    its layers from the config, and gives :meth:`features` (a pair -> what the head reads);
    ``self.head`` (:class:`~xvo.model.heads.VOHead`) and ``self.decoders`` are the same kind in
    every architecture."""

    architecture: ClassVar[str]
    config: ModelConfig

    def __init_subclass__(cls, architecture: str | None = None, **kwargs):
        super().__init_subclass__(**kwargs)
        if architecture is not None:
            cls.architecture = architecture
            _ARCHITECTURES[architecture] = cls

    def __init__(self, config: ModelConfig):
        super().__init__()
        if config.architecture != self.architecture:
            raise ValueError(f"{type(self).__name__}: the config names architecture {config.architecture!r}; "
                             "build it with xvo.model.build_model(config)")
        config.validate()
        self.config = config

    def forward(self, pair: torch.Tensor, aux: bool = True) -> XVOOutput:
        """(B, 6, H, W) RGB pair in [0, 1] (frame 1 then frame 2 on channels) at ``config.input_size``.

        ``aux=False`` skips the auxiliary decoders (pose and uncertainty only).
        """
        h, w = self.config.input_size
        if pair.dim() != 4 or pair.shape[1] != 6 or tuple(pair.shape[-2:]) != (h, w):
            raise ValueError(f"{type(self).__name__}: expected input (B, 6, {h}, {w}), got {tuple(pair.shape)}")
        return self._outputs(self.features(pair), aux)

    def _outputs(self, tokens: torch.Tensor, aux: bool) -> XVOOutput:
        pose, fisher, log_sigma = self.head(tokens)
        out = XVOOutput(pose=pose, fisher=fisher, euler_unit=self.config.euler_unit,
                        pose_scale=self.head.pose_std if self.head.standardize else None,
                        translation_log_sigma=log_sigma)
        if aux:
            for task, dec in self.decoders.items():
                setattr(out, task, dec(tokens))
        return out

    def features(self, pair: torch.Tensor) -> torch.Tensor:
        """(B, 6, H, W) -> what the head and the decoders read."""
        raise NotImplementedError

    @property
    def reuses_frame_features(self) -> bool:
        """Whether a frame sequence can compute per-frame features once (``frame_pyramid`` +
        ``forward_pyramids``, the XVO network); the default: each pair is seen as a whole."""
        return False

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per part (the architecture's own parts), ``teacher`` and ``total``."""
        raise NotImplementedError

    @property
    def flow_encoder(self) -> nn.Module | None:
        """The pre-trainable flow encoder, which training may run at its own learning rate
        (``optim.encoder_lr_scale``); None for an architecture without one."""
        return None

    def prepare_frames(self, frames: Any) -> torch.Tensor:
        """uint8 frames (H, W, 3) or (N, H, W, 3), any size -> (N, 3, h, w) float input in [0, 1],
        resized as :meth:`prepare` resizes them."""
        a = as_frames(frames)
        h, w = self.config.input_size
        p = self._input_like()
        return torch.from_numpy(resize_frames(a, h, w, self.config.input_fit)).to(p.device).permute(0, 3, 1, 2).to(p.dtype).div_(255.0)

    def _input_like(self) -> torch.Tensor:
        """A parameter whose device and dtype the network's input takes: the head's, which stays in
        the model's own precision while a stream holds the body's weights in bf16
        (:func:`xvo.model.runtime.lower_precision_weights`)."""
        return next(self.head.parameters())

    def pair_arrays(self, out: XVOOutput, aux: bool = False) -> dict[str, np.ndarray]:
        """Network outputs -> float64 arrays: ``pose6`` (B, 6) translation + Euler degrees, ``fisher``
        (B, 3, 3), ``entropy`` (B,) nats, ``spread`` (B, 3) degrees, ``translation_sigma`` (B,) metres
        (with ``head.translation_sigma``), and the auxiliary outputs."""
        from .. import fisher as mf

        A = out.fisher.double()
        items = {"pose6": torch.cat((out.translation, out.euler), 1).double(), "fisher": A,
                 "entropy": mf.entropy(A), "spread": mf.axis_spread(A, degrees=True)}
        if out.translation_log_sigma is not None:
            items["translation_sigma"] = out.translation_log_sigma.double().exp()
        if aux:
            items.update({t: getattr(out, t).float() for t in self.config.aux})
        return {k: v.cpu().numpy() for k, v in items.items()}

    # ------------------------------------------------------------------ inference
    def prepare(self, img1: Any, img2: Any) -> torch.Tensor:
        """uint8 frames (H, W, 3) or (N, H, W, 3), any size -> (N, 6, h, w) float input.

        Each whole frame is resized to ``config.input_size`` (no crop, the aspect ratio follows
        the network: the model has no intrinsics to keep consistent): area averaging when
        shrinking, bilinear when enlarging, with OpenCV.
        """
        a, b = as_frames(img1), as_frames(img2)
        if a.shape != b.shape:
            raise ValueError(f"predict: frames differ in shape: {a.shape} vs {b.shape}")
        h, w = self.config.input_size
        fit = self.config.input_fit
        x = np.concatenate([resize_frames(a, h, w, fit), resize_frames(b, h, w, fit)], axis=-1)  # (N, h, w, 6)
        p = self._input_like()
        return torch.from_numpy(x).to(p.device).permute(0, 3, 1, 2).to(p.dtype).div_(255.0)

    @torch.no_grad()
    def predict_pairs(self, img1: Any, img2: Any, aux: bool = False, batch_size: int = 8) -> PairPrediction:
        """Relative pose and uncertainty for N frame pairs (uint8 (N, H, W, 3) arrays or lists of frames).

        Runs the default inference path of :mod:`xvo.model.runtime` (float32, channels-last on
        the CPU); a frame sequence is cheaper through :func:`xvo.infer.predict_frames`, which
        computes each frame's features once."""
        from . import runtime
        was_training = self.training
        self.eval()
        try:
            a, b = as_frames(img1), as_frames(img2)
            parts: dict[str, list[np.ndarray]] = {}
            fast = runtime.use_channels_last(next(self.parameters()).device, self.config.input_size)
            with runtime.channels_last_weights(self, fast):
                for s in range(0, len(a), batch_size):
                    x = self.prepare(a[s : s + batch_size], b[s : s + batch_size])
                    out = self(runtime.to_channels_last(x) if fast else x, aux=aux)
                    for k, v in self.pair_arrays(out, aux).items():
                        parts.setdefault(k, []).append(v)
        finally:
            self.train(was_training)
        return pair_prediction({k: np.concatenate(v) for k, v in parts.items()}, self.config)

    def predict_pair(self, img1: np.ndarray, img2: np.ndarray, aux: bool = False) -> PairPrediction:
        """Relative pose of frame 2 w.r.t. frame 1 for two uint8 (H, W, 3) RGB frames of any size."""
        if np.asarray(img1).ndim != 3:
            raise ValueError(f"predict_pair: expected one (H, W, 3) frame, got shape {np.asarray(img1).shape}")
        return self.predict_pairs(img1, img2, aux=aux, batch_size=1)[0]

    def save(self, path: str | Path, training: dict[str, Any] | None = None) -> Path:
        """Write ``path`` (.safetensors) and its ``.json`` sidecar atomically; returns the weights path."""
        return save_model(self, path, training=training)


def parameter_count(module: nn.Module) -> int:
    """The number of parameters of ``module``."""
    return sum(p.numel() for p in module.parameters())


def build_model(config: ModelConfig) -> PoseNetwork:
    """The network ``config.architecture`` names, with fresh weights.

    >>> from xvo.model import build_model, model_config
    >>> type(build_model(model_config("small"))).__name__
    'XVO'
    """
    if config.architecture not in _ARCHITECTURES:
        raise InputError(f"unknown architecture {config.architecture!r} (known: {', '.join(sorted(_ARCHITECTURES))})")
    return _ARCHITECTURES[config.architecture](config)


def load_model(path: str | Path | None = None, config: ModelConfig | None = None,
               map_location: str | torch.device = "cpu") -> PoseNetwork:
    """Load a checkpoint written by :meth:`PoseNetwork.save` (``.safetensors`` + ``.json``, or
    their folder) onto ``map_location``, in eval mode; ``path=None``: the model the package ships
    (:mod:`xvo.model.default`). The one loader of the package: every way a checkpoint can be
    wrong is one :class:`~xvo.errors.InputError` naming the file (weights without their
    sidecar, a sidecar that is binary or not a JSON object, NaN or infinite weights, missing
    or extra tensors: :func:`~xvo.model.checkpoint.read_sidecar`,
    :func:`~xvo.model.checkpoint.load_weights`).

    With ``config`` given, a checkpoint of another configuration is an error listing the
    differing keys.
    """
    if path is None:
        from .default import default_model_path

        path = default_model_path(check=True)
    meta = read_sidecar(path)
    weights, sidecar = checkpoint_paths(path)
    stored = config_from_dict(meta["config"])
    if config is not None:
        keys = config_diff(dataclasses.asdict(stored), dataclasses.asdict(config))
        if keys:
            raise InputError(f"checkpoint configuration differs from the requested one in: {', '.join(keys)}",
                             sidecar)
    model = build_model(stored)
    load_weights(model, weights, map_location=map_location)
    return model.to(map_location).eval()


MIRROR_SIGNS = np.array([-1.0, 1.0, 1.0, 1.0, -1.0, -1.0])
"""Signs that map a ``pose6`` (tx, ty, tz, ex, ey, ez) seen in mirrored images back: F R F, F t
with F = diag(-1, 1, 1) negates tx, the yaw ey and the roll ez (exact for R = Rz Ry Rx)."""


def mirror_average(arrays: dict[str, np.ndarray], mirrored: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Average :meth:`PoseNetwork.pair_arrays` of N pairs with those of the same pairs mirrored left-right.

    The mirrored prediction is mapped back (``pose6`` times :data:`MIRROR_SIGNS`, A -> F A F)
    and the two are averaged: ``pose6`` and the matrix-Fisher parameter A (the mean of the two
    parameters, not their product, which would count one pair as two independent views and
    double the confidence); entropy and spread are those of the mean A; the translation's sigma
    is the mean of the two. Auxiliary outputs are
    not averaged (dense maps would need mirroring back).

    >>> import numpy as np
    >>> A = np.diag([5.0, 4.0, 3.0])[None]
    >>> a = {"pose6": np.array([[0.2, 0.0, 1.0, 0.0, 1.0, 0.1]]), "fisher": A}
    >>> m = {"pose6": np.array([[-0.2, 0.0, 1.2, 0.0, -1.0, -0.1]]), "fisher": A}
    >>> mirror_average(a, m)["pose6"].round(3).tolist()
    [[0.2, 0.0, 1.1, 0.0, 1.0, 0.1]]
    """
    from .. import fisher as mf
    from ..geometry import MIRROR

    if arrays["pose6"].shape != mirrored["pose6"].shape:
        raise ValueError(f"mirror_average: {arrays['pose6'].shape} pairs vs {mirrored['pose6'].shape} mirrored")
    A = 0.5 * (arrays["fisher"] + MIRROR @ mirrored["fisher"] @ MIRROR)
    At = torch.from_numpy(A)
    out = {"pose6": 0.5 * (arrays["pose6"] + mirrored["pose6"] * MIRROR_SIGNS), "fisher": A,
           "entropy": mf.entropy(At).numpy(), "spread": mf.axis_spread(At, degrees=True).numpy()}
    if "translation_sigma" in arrays:
        out["translation_sigma"] = 0.5 * (arrays["translation_sigma"] + mirrored["translation_sigma"])
    return out


def pair_prediction(arrays: dict[str, np.ndarray], config: ModelConfig) -> PairPrediction:
    """:meth:`PoseNetwork.pair_arrays` output (batch N) -> a :class:`PairPrediction` of N pairs of a model
    of ``config``: the one place where raw outputs become poses (pairs and streams alike)."""
    from ..geometry import euler_to_rotation, make_pose, rotation_to_euler

    pose6 = arrays["pose6"]
    t, e = pose6[:, :3], pose6[:, 3:]
    if config.rotation == "fisher-mode":  # the released code's test path: the mode of A, U V^T
        from .. import fisher as mf

        R = mf.mode(torch.from_numpy(arrays["fisher"])).numpy()
        e = rotation_to_euler(R, degrees=True)
    else:
        R = euler_to_rotation(e, degrees=True)
    pose = make_pose(R, t)
    aux_out = {k: arrays[k] for k in config.aux if k in arrays}
    return PairPrediction(pose, t, e, arrays["fisher"], arrays["entropy"], arrays["spread"], aux_out,
                          arrays.get("translation_sigma"))


__all__ = ["MIRROR_SIGNS", "PairPrediction", "PoseNetwork", "XVOOutput", "build_model", "load_model", "mirror_average",
           "pair_prediction", "parameter_count"]
