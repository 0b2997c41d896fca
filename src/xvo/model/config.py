"""Typed configuration of the XVO network and its losses.

Two presets: ``paper`` (the network of the paper, 384 x 640 input) and ``small`` (the same
structure with narrow channels and 96 x 160 input, plus an early-fusion branch on the pixels
(``pair_stem``) that the coarse flow of so small an input needs; trains on a laptop CPU). Any preset can
be adjusted with ``key=value`` overrides (see :func:`xvo.config.apply_overrides`).

>>> cfg = model_config("small", aux=("audio", "seg"))
>>> cfg.input_size, cfg.aux
((96, 160), ['audio', 'seg'])
>>> cfg.token_grid
(8, 10)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ..config import apply_overrides, check_int, check_ints, check_range, from_dict, load_config
from ..constants import AUDIO_RATE, RHO
from ..errors import InputError

AUX_TASKS = ("audio", "seg", "flow", "depth")
MAX_SIDE = 8192  # pixels: an input, a patch or a decoder output side
MAX_WIDTH = 65536  # channels of one layer


@dataclass
class EncoderConfig:
    """MaskFlownet-style two-stage flow encoder cut at 1/4 resolution."""

    pyramid: list[int] = field(default_factory=lambda: [16, 32, 64, 96, 128, 196])
    """Channels of the 6 pyramid levels (1/2 ... 1/64); three 3x3 convs per level."""
    dense: list[int] = field(default_factory=lambda: [128, 128, 96, 64, 32])
    """Growth of the DenseNet-style flow estimator at every level."""
    context: list[int] = field(default_factory=lambda: [128, 128, 128, 96, 64, 32])
    """Dilated context network refining the stage-1 flow at 1/4 (dilations 1,2,4,8,16,1)."""
    upfeat: int = 16
    """Channels of the up-sampled features passed from one level to the next."""
    md1: int = 4
    """Max displacement of the stage-1 correlation ((2 md + 1)^2 = 81 channels)."""
    md2: int = 2
    """Max displacement of the stage-2 correlations (25 channels each)."""
    stages: int = 2
    """2: MaskFlownet (the paper). 1: MaskFlownet-S, the first stage alone: the map is the 1/4
    flow estimator's dense features and the refined stage-1 flow (30 % cheaper; ``small``)."""
    variant: Literal["xvo", "maskflownet"] = "xvo"
    """``xvo``: this project's encoder (flows in pixels of their level, (dx, dy), warping by
    grid sampling, a stage 2 that refines on the warped frame). ``maskflownet``: the function
    of the authors' released encoder, so that their checkpoints import exactly (deformable
    warping, MaskFlownet's up-sampling and flow units, the released stage 2 and its quirks;
    docs/model.md, "Released checkpoints"). Needs ``stages: 2``."""
    flow_scale: float = 20.0
    """``maskflownet`` only: a flow value f means f * flow_scale / stride pixels of its level
    (MaskFlownet's 20 x flow_multiplier; the KITTI weights use multiplier 1)."""


@dataclass
class TransformerConfig:
    kind: Literal["vit", "conv"] = "vit"
    """``vit``: the paper's patch embedding + self-attention blocks. ``conv``: a convolutional
    token encoder (3x3 conv + BatchNorm + ReLU blocks, then average pooling to the token grid):
    the same (B, N, width) tokens for the head and the decoders, and what learns pose within a
    CPU budget (docs/benchmarks.md, "Learning benchmark")."""
    patch: tuple[int, int] = (12, 16)
    """Patch size (rows, cols) on the encoder map (``vit``); the token grid is map / patch."""
    width: int = 256
    depth: int = 4
    heads: int = 4
    mlp: int = 1024
    dropout: float = 0.0
    norm_eps: float = 1e-5
    """Epsilon of the blocks' and the final LayerNorms (the released timm ViT uses 1e-6)."""


@dataclass
class HeadConfig:
    hidden: int = 128
    activation: Literal["tanh", "gelu"] = "tanh"
    """Hidden activation: ``tanh`` is the paper's; ``gelu`` does not saturate."""
    norm: Literal["none", "layer", "batch"] = "none"
    """Normalisation before each hidden activation. ``batch`` (BatchNorm) removes what every pair
    shares (the position embeddings, the mean motion) and scales what differs between pairs to
    unit variance; ``layer`` (LayerNorm) only fixes the scale. Without either, a tanh head's
    pre-activations grow until every unit saturates and no gradient passes."""
    standardize: bool = False
    """Regress z-scores of the pose, ``pose = pose_mean + pose_std * raw`` with the training
    labels' statistics (buffers, set by the trainer): every axis weighs the same in the loss
    and the output starts at the mean step, not at 0."""
    fisher_init_std: float = 0.01
    """Std of the initial weights of the 9-number matrix-Fisher output (small A at start)."""
    translation_sigma: bool = False
    """A seventh output, log sigma: the translation's own uncertainty, an isotropic Gaussian of
    std sigma (metres) about the predicted translation, fitted by its NLL (``loss.lambda_t``). The
    matrix-Fisher describes the rotation only, so without it nothing ranks translation errors."""


@dataclass
class DenseDecoderConfig:
    """FCN of transposed convolutions shared by the seg / flow / depth decoders."""

    channels: list[int] = field(
        default_factory=lambda: [256, 256, 128, 128, 128, 64, 64, 64, 32, 32, 32]
    )
    """Output channels of each transposed conv (its length is the number of layers)."""
    out_size: tuple[int, int] | None = None
    """Output (rows, cols); ``None`` means the encoder grid, H/4 x W/4 of the input."""


@dataclass
class AudioDecoderConfig:
    length: int = AUDIO_RATE // 10
    """L: samples per channel of the pair window (0.1 s at 44.1 kHz)."""
    adapter: int = 128
    """Channels of the lean token adapter (1x1 conv on the 80-token sequence)."""
    unet: list[int] = field(default_factory=lambda: [128, 192, 256])
    """U-Net channels at token length, /2 and /4 (self-attention at the bottom)."""
    up: list[int] = field(default_factory=lambda: [128, 64, 64, 32, 32, 16])
    """Channels of the x2 up-sampling stages from the token length to >= L."""
    heads: int = 4


@dataclass
class LossConfig:
    """Weights and conventions of
    L = L_vo + l_step L_step + l_u L_unc + l_a L_audio + l_s L_seg + l_f L_flow + l_d L_depth."""

    lambda_theta: float = 1.0
    lambda_step: float = 0.0
    """Weight of the log step-length term (log(|t_pred| + step_eps) - log(|t| + step_eps))^2:
    errors relative to the step, so 0.1 m too long on a 0.25 m step costs what 0.31 m does on 1 m.
    0 (the paper): the pose term alone, whose absolute errors let slow pairs drift to the mean."""
    step_eps: float = 0.1
    """Metres added to both step lengths of the log term: still pairs (0 m) stay finite."""
    vo_reduction: Literal["mean", "sum"] = "mean"
    """``mean`` averages the six squared errors (released code); ``sum`` is the paper's norm."""
    lambda_u: float = 0.1
    lambda_t: float = 0.1
    """Weight of the translation NLL (with ``head.translation_sigma``), computed on the detached
    translation error: it fits sigma to the errors without pulling the pose towards easy pairs."""
    rho: float = RHO
    lambda_a: float = 0.01
    lambda_s: float = 0.01
    lambda_f: float = 0.01
    lambda_d: float = 0.01
    stft_n_fft: int = 512
    stft_hop: int = 128
    stft_weight: float = 1.0
    """Weight of the STFT-magnitude term inside L_audio."""
    dice_smooth: float = 1.0
    """Additive smoothing of the Dice ratio (an empty label and an empty prediction give 0)."""


@dataclass
class PlainCNNConfig:
    """The body of the ``plain-cnn`` architecture (:mod:`xvo.model.peer`)."""

    channels: list[int] = field(default_factory=lambda: [32, 64, 128, 256])
    """Stage widths (each stage: a stride-2 and a stride-1 conv block). Half widths train 4x
    faster per step (``xvo demo --quick``)."""
    input: Literal["frames", "flow"] = "frames"
    """What the body reads: ``frames``, the stacked RGB pair (6 channels); ``flow``, OpenCV's DIS
    optical flow between the two grey frames at ``input_size`` plus two channels of pixel
    coordinates (4 channels; preset ``flow-cnn``): an input that looks alike in the synthetic
    world and on real video."""
    texture: bool = False
    """With ``input: flow``: a fifth channel, the local texture strength of frame 1 (the smaller
    eigenvalue of its structure tensor, log-compressed): where a patch-matching flow can be
    trusted. On smooth asphalt, blur or compression DIS reads little of the true motion; with
    this channel the network can tell flow that is small from flow that is missing."""


@dataclass
class ModelConfig:
    name: str = "paper"
    architecture: Literal["xvo", "plain-cnn"] = "xvo"
    """``xvo``: flow encoder -> tokens -> head (its sections: ``encoder``, ``pair_stem``,
    ``transformer``, ``dense``, ``audio``); ``plain-cnn``: the learning benchmark's peer, a plain
    CNN with BatchNorm on the stacked pair or on its optical flow (its section: ``cnn``). Both
    share the input, the head and the losses."""
    input_size: tuple[int, int] = (384, 640)
    """Network input (rows, cols); frames of any size are resized to it."""
    input_fit: Literal["stretch", "crop"] = "stretch"
    """How a frame of another aspect ratio becomes ``input_size``: ``stretch`` resizes the whole
    frame (the paper); ``crop`` takes its centred band of the input's aspect ratio first, so that
    pixels stay square and a 16:9 dashcam frame is not squashed (in training and inference alike)."""
    test_time_mirror: bool = False
    """Whether sequence inference (``xvo run``, ``xvo label``, :mod:`xvo.stream`, :mod:`xvo.infer`)
    averages each pair's prediction with that of the pair mirrored left-right unless the caller
    says otherwise: twice the cost, for a model trained with mirrored flips (the shipped model:
    it lowers its errors on real and synthetic drives alike, docs/model-card.md)."""
    aux: list[str] = field(default_factory=list)
    """Auxiliary tasks, any subset of ``audio``, ``seg``, ``flow``, ``depth`` (empty: teacher)."""
    euler_unit: Literal["deg", "rad"] = "deg"
    """Unit the network regresses Euler angles in (outputs are always reported in degrees)."""
    rotation: Literal["euler", "fisher-mode"] = "euler"
    """Where a prediction's rotation comes from: the regressed Euler angles, or the mode of the
    matrix-Fisher distribution (U V^T of A's proper SVD), which the released code's test path
    uses for its trajectories (preset ``released``). The reported Euler angles follow it."""
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    pair_stem: list[int] = field(default_factory=list)
    """Channels [c1, c2] of an early-fusion branch beside the flow encoder (empty: none, the
    paper): two stride-2 stages of 3x3 conv + BatchNorm + ReLU on the stacked pair, down to the
    encoder's 1/4 grid, concatenated to its map (FlowNetS-style fusion). At 96 x 160 the 1/4 flow
    is coarser than the motion of one frame; the branch sees the pixels' sub-pixel changes."""
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    dense: DenseDecoderConfig = field(default_factory=DenseDecoderConfig)
    audio: AudioDecoderConfig = field(default_factory=AudioDecoderConfig)
    cnn: PlainCNNConfig = field(default_factory=PlainCNNConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        self.validate()

    @property
    def encoder_size(self) -> tuple[int, int]:
        """(rows, cols) of the encoder output map: the 1/4 level of the pyramid."""
        h, w = self.input_size
        for _ in range(2):
            h, w = (h + 1) // 2, (w + 1) // 2
        return h, w

    @property
    def token_grid(self) -> tuple[int, int]:
        (h, w), (ph, pw) = self.encoder_size, self.transformer.patch
        return h // ph, w // pw

    @property
    def dense_out_size(self) -> tuple[int, int]:
        return tuple(self.dense.out_size) if self.dense.out_size is not None else self.encoder_size

    def _check_sizes(self) -> None:
        """Sizes, widths and weights a network can be built from: positive integers of sane
        magnitude (a width of 1e9 would ask for terabytes), finite non-negative weights."""
        if len(self.input_size) != 2:
            raise InputError(f"model.input_size: [rows, cols], got {self.input_size}")
        check_ints("model.input_size", self.input_size, 8, MAX_SIDE)
        check_ints("model.cnn.channels", self.cnn.channels, 1, MAX_WIDTH)
        check_ints("model.pair_stem", self.pair_stem, 1, MAX_WIDTH)
        enc, tr, head, audio = self.encoder, self.transformer, self.head, self.audio
        for name in ("pyramid", "dense", "context"):
            check_ints(f"model.encoder.{name}", getattr(enc, name), 1, MAX_WIDTH)
        for name in ("upfeat", "md1", "md2"):
            check_int(f"model.encoder.{name}", getattr(enc, name), 1, MAX_WIDTH)
        if len(tr.patch) != 2:
            raise InputError(f"model.transformer.patch: [rows, cols], got {tr.patch}")
        check_ints("model.transformer.patch", tr.patch, 1, MAX_SIDE)
        for name in ("width", "heads", "mlp"):
            check_int(f"model.transformer.{name}", getattr(tr, name), 1, MAX_WIDTH)
        check_int("model.transformer.depth", tr.depth, 0, 256)
        check_range("model.transformer.dropout", tr.dropout, 0.0, 1.0)
        if tr.dropout >= 1.0:
            raise InputError(f"model.transformer.dropout must be below 1 (1 drops everything), got {tr.dropout}")
        check_range("model.transformer.norm_eps", tr.norm_eps, 0.0, 1.0, low_open=True)
        check_int("model.head.hidden", head.hidden, 1, MAX_WIDTH)
        check_range("model.head.fisher_init_std", head.fisher_init_std, 0.0, 10.0)
        check_ints("model.dense.channels", self.dense.channels, 1, MAX_WIDTH)
        if self.dense.out_size is not None:
            check_ints("model.dense.out_size", self.dense.out_size, 1, MAX_SIDE)
        check_int("model.audio.length", audio.length, 1, 10**7)
        for name in ("adapter", "heads"):
            check_int(f"model.audio.{name}", getattr(audio, name), 1, MAX_WIDTH)
        check_ints("model.audio.unet", audio.unet, 1, MAX_WIDTH)
        check_ints("model.audio.up", audio.up, 1, MAX_WIDTH)
        loss = self.loss
        for f in dataclasses.fields(loss):
            v = getattr(loss, f.name)
            if f.name.startswith("lambda_") or f.name in ("rho", "stft_weight", "dice_smooth"):
                check_range(f"model.loss.{f.name}", v, 0.0, 1e6)
        check_range("model.loss.step_eps", loss.step_eps, 0.0, 1e3, low_open=True)
        for name in ("stft_n_fft", "stft_hop"):
            check_int(f"model.loss.{name}", getattr(loss, name), 1, 1 << 16)

    def validate(self) -> None:
        bad = [t for t in self.aux if t not in AUX_TASKS]
        if bad:
            raise InputError(f"model.aux: unknown task(s) {bad}; known: {list(AUX_TASKS)}")
        if len(set(self.aux)) != len(self.aux):
            raise InputError(f"model.aux: repeated task in {self.aux}")
        self.aux = [t for t in AUX_TASKS if t in self.aux]  # canonical order
        self._check_sizes()
        if self.encoder.stages not in (1, 2):
            raise InputError(f"model.encoder.stages: 1 or 2, got {self.encoder.stages}")
        if len(self.encoder.pyramid) != 6:
            raise InputError(f"model.encoder.pyramid: expected 6 levels, got {self.encoder.pyramid}")
        if self.rotation not in ("euler", "fisher-mode"):
            raise InputError(f"model.rotation: 'euler' or 'fisher-mode', got {self.rotation!r}")
        if self.encoder.variant not in ("xvo", "maskflownet"):
            raise InputError(f"model.encoder.variant: 'xvo' or 'maskflownet', got {self.encoder.variant!r}")
        if self.encoder.variant == "maskflownet" and self.encoder.stages != 2:
            raise InputError("model.encoder.variant: maskflownet is the released two-stage encoder; it needs stages: 2")
        if self.pair_stem and len(self.pair_stem) != 2:
            raise InputError(f"model.pair_stem: two stage widths [c1, c2] or [], got {self.pair_stem}")
        if self.input_fit not in ("stretch", "crop"):
            raise InputError(f"model.input_fit: 'stretch' or 'crop', got {self.input_fit!r}")
        checks = {"xvo": self._validate_xvo, "plain-cnn": self._validate_plain_cnn}
        if self.architecture not in checks:
            raise InputError(f"model.architecture: one of {', '.join(checks)}, got {self.architecture!r}")
        checks[self.architecture]()

    def _validate_plain_cnn(self) -> None:
        """The peer has no encoder map, tokens or decoders to fit: only its own section."""
        cnn = self.cnn
        if not cnn.channels or min(cnn.channels) < 1:
            raise InputError(f"model.cnn.channels: one positive width per stage, got {cnn.channels}")
        if cnn.input not in ("frames", "flow"):
            raise InputError(f"model.cnn.input: 'frames' or 'flow', got {cnn.input!r}")
        if cnn.texture and cnn.input != "flow":
            raise InputError("model.cnn.texture: a channel of the flow input (cnn.input: flow)")
        if set(self.aux) - {"audio"}:
            raise InputError(f"model.aux: the plain-cnn peer has only the audio decoder (seg, flow and depth "
                             f"need a token grid), got {self.aux}")

    def _validate_xvo(self) -> None:
        """The encoder map, the token grid and the decoders' output must tile one another."""
        if self.cnn != PlainCNNConfig():
            raise InputError("model.cnn: settings of the plain-cnn architecture (cnn.input: flow included); "
                             "this config's architecture is xvo")
        h, w = self.encoder_size
        ph, pw = self.transformer.patch
        if h % ph or w % pw:
            raise InputError(
                f"model.transformer.patch: {ph}x{pw} does not tile the {h}x{w} encoder map "
                f"of input {self.input_size[0]}x{self.input_size[1]}"
            )
        if self.transformer.width % self.transformer.heads:
            raise InputError("model.transformer.width must be a multiple of heads")
        gh, gw = self.token_grid
        oh, ow = self.dense_out_size
        if oh % gh or ow % gw:
            raise InputError(
                f"model.dense.out_size: {oh}x{ow} is not an integer multiple of the {gh}x{gw} token grid"
            )

    def with_aux(self, aux: list[str] | tuple[str, ...]) -> ModelConfig:
        return dataclasses.replace(self, aux=list(aux))


def _paper() -> ModelConfig:
    return ModelConfig()


def _small() -> ModelConfig:
    return ModelConfig(
        name="small",
        input_size=(96, 160),
        encoder=EncoderConfig(
            pyramid=[8, 12, 16, 24, 32, 48],
            dense=[32, 32, 24, 16, 8],
            context=[32, 32, 32, 24, 16, 8],
            upfeat=8,
            stages=1,
        ),
        pair_stem=[32, 64],
        transformer=TransformerConfig(kind="conv", patch=(3, 4), width=64, depth=4, heads=4, mlp=256),
        head=HeadConfig(hidden=128, activation="gelu", norm="batch", standardize=True),
        dense=DenseDecoderConfig(channels=[64, 32, 32, 16, 16, 16, 8, 8, 8, 8, 8]),
        audio=AudioDecoderConfig(length=4410, adapter=32, unet=[32, 48, 64], up=[32, 16, 16, 8, 8, 8], heads=2),
    )


def _small_paper() -> ModelConfig:
    """``small`` with the paper's head exactly (tanh, raw targets): collapses on a CPU budget."""
    cfg = _small()
    cfg.name = "small-paper"
    cfg.encoder.stages = 2
    cfg.pair_stem = []
    cfg.transformer = TransformerConfig(patch=(3, 4), width=64, depth=4, heads=4, mlp=256)
    cfg.head = HeadConfig(hidden=64)
    return cfg


def _released() -> ModelConfig:
    """The authors' released teacher, function for function: ``xvo import xvo-official`` writes it."""
    cfg = _paper()
    cfg.name = "released"
    cfg.encoder.variant = "maskflownet"
    cfg.transformer.norm_eps = 1e-6
    cfg.rotation = "fisher-mode"
    return cfg


def _plain_cnn() -> ModelConfig:
    cfg = _small()  # input size and (unused) token grid of ``small``
    cfg.name, cfg.architecture = "plain-cnn", "plain-cnn"
    cfg.head = HeadConfig(hidden=256, activation="gelu", standardize=True)
    return cfg


def _flow_cnn() -> ModelConfig:
    """The plain CNN on DIS flow at 96 x 320 (KITTI's aspect ratio): the default model of ``xvo run``."""
    cfg = _plain_cnn()
    cfg.name, cfg.input_size = "flow-cnn", (96, 320)
    cfg.cnn = PlainCNNConfig(channels=[32, 64, 96, 128, 192], input="flow")
    return cfg


PRESETS = {"paper": _paper, "released": _released, "small": _small, "small-paper": _small_paper,
           "plain-cnn": _plain_cnn, "flow-cnn": _flow_cnn}


def model_config(
    name: str | Path = "paper",
    aux: list[str] | tuple[str, ...] | None = None,
    overrides: list[str] | None = None,
) -> ModelConfig:
    """A preset by name (``paper``, ``small``) or a YAML file, with ``aux`` and ``key=value`` overrides.

    A YAML file may name a preset to start from with ``base: small``.
    """
    key = str(name)
    if key in PRESETS:
        cfg = PRESETS[key]()
    elif key.endswith((".yaml", ".yml")):
        from ..config import deep_update, read_yaml

        path = Path(key)
        data = read_yaml(path, "model config")  # one-line InputError for a missing or malformed file
        base = data.pop("base", "paper")
        if base not in PRESETS:
            raise InputError(f"base: unknown preset {base!r}; known: {sorted(PRESETS)}", path)
        merged = deep_update(dataclasses.asdict(PRESETS[base]()), data)
        cfg = from_dict(ModelConfig, merged, where=str(path))
    else:
        raise InputError(f"unknown model config {key!r}: use one of {sorted(PRESETS)} or a .yaml file")
    if aux is not None:
        cfg = cfg.with_aux(list(aux))
    if overrides:
        cfg = apply_overrides(cfg, overrides)
    return cfg


def config_from_dict(data: dict) -> ModelConfig:
    """Inverse of :func:`dataclasses.asdict` for :class:`ModelConfig` (checkpoints)."""
    return from_dict(ModelConfig, data, where="model config")


__all__ = [
    "AUX_TASKS",
    "AudioDecoderConfig",
    "DenseDecoderConfig",
    "EncoderConfig",
    "HeadConfig",
    "LossConfig",
    "ModelConfig",
    "PRESETS",
    "PlainCNNConfig",
    "TransformerConfig",
    "config_from_dict",
    "load_config",
    "model_config",
]
