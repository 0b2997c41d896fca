"""The typed configuration of ``xvo experiment recipe`` (one YAML per grid under ``configs/``).

A grid names the domains (the labelled source, the unlabelled pool, the targets never trained
on, the real columns), the rows (each a training config of ``configs/`` plus which
pseudo-labels it reads), the settings every row shares at this grid's size (``train``: the
``key=value`` overrides that make a paper-sized row a CPU-sized one), the filter and the seeds.

>>> cfg = RecipeConfig(rows={"teacher": RowSpec(config="teacher_nuscenes", labels="none")})
>>> cfg.seeds, cfg.filter.rule, cfg.rows["teacher"].labels
(3, 'entropy', 'none')
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from ..errors import InputError

if TYPE_CHECKING:
    import numpy as np

GRIDS = ("toy", "quick", "real", "paper")
"""The shipped grids: ``configs/experiment_recipe_<grid>.yaml``."""


@dataclass
class DomainSpec:
    """Synthetic sequences of one camera domain."""

    preset: str = "kitti"
    """Synthetic camera preset (``kitti``, ``nuscenes``, ``argoverse2``, ``youtube``)."""
    sequences: int = 4
    frames: int = 40
    """Frames per sequence (a slice of this many poses of a trajectory file)."""
    scale: float = 0.25
    """Resolution scale of the preset (0.25: nuscenes 400 x 225)."""
    trajectories: str | None = None
    """Folder of KITTI-format trajectory files to drive along (relative to ``data_dir`` unless
    absolute); None: procedural drives (speed changing within and between them)."""
    regions: list[str] = field(default_factory=list)
    """Only the files of these regions (``<trajectories>/regions.json``: region -> file stems)."""
    exclude_regions: list[str] = field(default_factory=list)
    """Never the files of these regions (e.g. the source's region, for held-out targets)."""
    exclude: list[str] = field(default_factory=list)
    """File stems never used (e.g. KITTI ``07``, the real column)."""
    seed: int = 0
    """Seed of the worlds and of the slices' start frames."""
    focal_scale: float = 1.0
    traffic_scale: float = 1.0
    """Moving vehicles and pedestrians relative to the preset's."""
    crossings_per_km: float | None = None
    """Intersections per km along the trajectories (None: the generator's original rule, one
    per whole 250 m of a world, so slices under about 40 m of driving see none)."""
    audio: bool = True
    texture: list[float] = field(default_factory=lambda: [0.0, 0.0])
    """Contrast of the worlds' fine surface detail (``xvo.synth.presets.SceneSettings.texture``),
    drawn uniformly from this [low, high] range per sequence: 0 is the plain, flat-coloured world;
    a network on DIS flow needs texture to see DIS read the motion as on real frames."""


@dataclass
class RealSpec:
    """A real recording with ground truth: a folder of frames and a trajectory file."""

    images: str = ""
    """Folder of frames (relative to ``data_dir`` unless absolute); grey frames are read as RGB."""
    poses: str = ""
    """KITTI-format ground truth; its first len(frames) poses are used."""
    frames: int | None = None
    """Use only the first this many frames (None: all)."""
    crop: float = 1.0
    """The central fraction of every frame in width and height (0.6: the same drive through a lens
    of 1.67x the focal length, the calibration-free claim on real pixels; 1: the whole frame)."""


@dataclass
class RealPoolSpec:
    """Real unlabelled videos added to the pool: ingested beside its rendered drives (``xvo
    ingest``: frames, times, audio) and pseudo-labelled with them. They have no ground truth,
    so the labels' check against the hidden poses counts them apart (the report gives their
    number and the share the filter keeps)."""

    videos: list[str] = field(default_factory=list)
    """Video files (relative to ``data_dir`` unless absolute)."""
    fps: float = 10.0
    """Frames per second decoded (the synthetic world's 10 Hz)."""
    max_side: int = 320
    """Longest side of the decoded frames in pixels (training resizes them to the model's input)."""


@dataclass
class RowSpec:
    """One row of the table: a training config and the pseudo-labels it reads."""

    config: str = ""
    """A shipped experiment name (``student_audio``) or a YAML file: model, aux, optimiser, ..."""
    labels: Literal["none", "filter", "all"] = "filter"
    """``none``: the source only (the teacher; any other such row starts from the teacher and
    trains on the source alone, what the student's extra steps do without pseudo-labels);
    ``filter``: the source + the kept pseudo-labels; ``all``: the source + every pseudo-label."""
    overrides: list[str] = field(default_factory=list)
    """``key=value`` overrides of this row only (after the grid's ``train``)."""


@dataclass
class FilterSpec:
    rule: Literal["entropy", "fraction", "sigma-fraction", "consistency-fraction"] = "entropy"
    """``entropy``: keep H < tau (the paper's tau_u); ``fraction``: keep the most confident
    ``fraction`` of the pool's pairs; ``sigma-fraction``: the ``fraction`` with the smallest
    translation sigma (a teacher with ``head.translation_sigma``); ``consistency-fraction``: the
    ``fraction`` whose prediction best agrees with the inverse of the pair played backwards."""
    tau: float | None = None
    """Entropy threshold in nats (None: the paper's tau_u = -5.668)."""
    fraction: float = 0.5
    per_sequence: bool = False
    """The ranked rules keep ``fraction`` of each sequence instead of the whole pool's
    (:mod:`xvo.train.label.pose`: a pool-wide cut of a score in metres keeps whole slow videos)."""


@dataclass
class RecipeConfig:
    name: str = "recipe"
    data_dir: str = ""
    """Folder that relative ``trajectories`` / real paths are read from (needed only by
    domains that drive along real trajectories and by the real columns)."""
    seeds: int = 3
    """Training seeds 0 .. seeds-1: a teacher per seed, its pseudo-labels and its students."""
    source: DomainSpec = field(default_factory=lambda: DomainSpec(preset="nuscenes"))
    """The labelled domain the teacher trains on."""
    pool: DomainSpec = field(default_factory=lambda: DomainSpec(preset="youtube"))
    """The unlabelled pool (its poses are moved aside: the report's hidden ground truth)."""
    pool_real: RealPoolSpec = field(default_factory=RealPoolSpec)
    """Real videos added to the unlabelled pool (none by default)."""
    targets: dict[str, DomainSpec] = field(default_factory=dict)
    """Evaluation domains, never trained on."""
    home: str = ""
    """The target that is the teacher's own domain (the source preset on held-out drives)."""
    real: dict[str, RealSpec] = field(default_factory=dict)
    """Real recordings evaluated like the targets; a missing one is left out with a note."""
    rows: dict[str, RowSpec] = field(default_factory=dict)
    """The rows; ``teacher`` (labels: none) is required: it labels the pool and starts every student."""
    teacher_model: str | None = None
    """A trained model as every seed's teacher instead of training one: ``default`` (the model the
    package ships) or a checkpoint file. The seeds then differ in their students only."""
    train: list[str] = field(default_factory=list)
    """``key=value`` overrides of every row's training config (model size, steps, optimiser)."""
    student_train: list[str] = field(default_factory=list)
    """Further overrides of the student rows (labels filter / all) only."""
    filter: FilterSpec = field(default_factory=FilterSpec)
    rounds: int = 1
    """Pseudo-labelling rounds; round r > 1 relabels the pool with ``next_teacher`` of round r - 1
    and trains every student row again from it."""
    next_teacher: str = "student_audio"
    next_round_rows: list[str] | None = None
    """The student rows trained again in rounds after the first (None: every one); the next
    teacher is always among them."""
    label_batch: int = 16
    eval_batch: int = 16
    device: str = "cpu"
    """Device of every training, labelling and evaluation (``auto``, ``cpu``, ``cuda``)."""
    workers: int = 0
    """DataLoader workers of each training run."""
    render_workers: int = 1
    """Processes rendering a domain's sequences (in addition to ``--jobs``)."""
    effect_metric: Literal["ate", "t_rel", "trans_err", "scale_error"] = "ate"
    """The metric the effects section compares rows on (lower is better)."""

    def __post_init__(self) -> None:
        if self.seeds < 1:
            raise InputError(f"seeds must be >= 1, got {self.seeds}")
        if self.rounds < 1:
            raise InputError(f"rounds must be >= 1, got {self.rounds}")

    def row_overrides(self, row: str) -> list[str]:
        """The training-config overrides of ``row``: the grid's, the students' and its own."""
        return [*self.train, *(self.student_train if row != "teacher" else []), *self.rows[row].overrides]

    def validate(self, where: str = "recipe") -> None:
        """Cross-field checks (after every override)."""
        from ..synth.presets import check_crossings_per_km

        if "teacher" not in self.rows:
            raise InputError(f"{where}: rows needs a 'teacher' row (it labels the pool); rows: {sorted(self.rows)}")
        if self.rows["teacher"].labels != "none":
            raise InputError(f"{where}: rows.teacher.labels must be 'none' (the teacher trains on the source only)")
        from ..layout import check_name

        for name in [*self.rows, *self.targets, *self.real, self.name]:  # each becomes a folder below --out
            check_name(name, f"{where}: name", None)
        from ..config import load_config
        from .config import TrainConfig, experiment_path

        for name, row in self.rows.items():
            if not row.config:
                raise InputError(f"{where}: rows.{name}.config: a training config is needed")
            try:  # every row's training config builds, with every override: before any step runs
                load_config(TrainConfig, experiment_path(row.config), self.row_overrides(name))
            except InputError as e:
                raise InputError(f"{where}: rows.{name} (config {row.config}, the grid's train overrides): {e}") from None
        if not self.targets:
            raise InputError(f"{where}: targets: at least one target domain is needed")
        if self.home and self.home not in self.targets:
            raise InputError(f"{where}: home {self.home!r} is not a target ({sorted(self.targets)})")
        if self.rounds > 1 and self.next_teacher not in self.rows:
            raise InputError(f"{where}: next_teacher {self.next_teacher!r} is not a row ({sorted(self.rows)})")
        unknown = [r for r in self.next_round_rows or [] if r not in self.rows or r == "teacher"]
        if unknown:
            raise InputError(f"{where}: next_round_rows: {unknown} are not student rows ({sorted(set(self.rows) - {'teacher'})})")
        if self.teacher_model is not None:
            self.teacher_path(where)
        for name, r in self.real.items():
            if not 0.05 <= r.crop <= 1.0:
                raise InputError(f"{where}: real.{name}.crop must lie in [0.05, 1], got {r.crop}")
        bad = [n for n in [*self.targets, *self.real] if not n.replace("-", "").replace("_", "").isalnum()]
        if bad or set(self.targets) & set(self.real):
            raise InputError(f"{where}: target and real names must be distinct words (letters, digits, - and _)")
        self._check_pool_videos(where)
        for name, d in {"source": self.source, "pool": self.pool, **{f"targets.{k}": v for k, v in self.targets.items()}}.items():
            if d.sequences < 1 or d.frames < 2:
                raise InputError(f"{where}: {name}: sequences >= 1 and frames >= 2 needed")
            check_crossings_per_km(d.crossings_per_km, f"{where}: {name}.crossings_per_km")
            if len(d.texture) != 2 or not 0.0 <= d.texture[0] <= d.texture[1] <= 10.0:
                raise InputError(f"{where}: {name}.texture: a range [low, high] within [0, 10], got {d.texture}")

    def teacher_path(self, where: str = "recipe") -> Path:
        """The file of ``teacher_model`` (``default``: the shipped model); a missing one is an InputError."""
        if self.teacher_model == "default":
            from ..model.default import default_model_path

            return default_model_path(check=True)
        path = self.data_path(str(self.teacher_model))
        if not path.is_file():
            raise InputError(f"{where}: teacher_model: no such checkpoint", path)
        return path

    def rows_of_round(self, rnd: int, students: list[str]) -> list[str]:
        """The student rows (of ``students``) trained in round ``rnd``."""
        if rnd == 1 or self.next_round_rows is None:
            return students
        return [r for r in students if r in self.next_round_rows or r == self.next_teacher]

    def _check_pool_videos(self, where: str) -> None:
        """Every real pool video is a file; the ingest settings are valid."""
        from ..data.ingest import IngestOptions

        spec = self.pool_real
        IngestOptions(fps=spec.fps, max_side=spec.max_side)  # checks both
        missing = [v for v in spec.videos if not self.data_path(v).is_file()]
        if missing:
            raise InputError(f"{where}: pool_real.videos: no such video file {str(self.data_path(missing[0]))!r} "
                             f"({len(missing)} of {len(spec.videos)} missing; set data_dir or absolute paths)")

    def data_path(self, p: str) -> Path:
        path = Path(p)
        return path if path.is_absolute() or not self.data_dir else Path(self.data_dir) / path


def grid_path(grid: str) -> Path:
    """The YAML file of ``--grid``: a shipped grid name or a path."""
    from .config import SHIPPED_CONFIGS

    if grid in GRIDS:
        return SHIPPED_CONFIGS / f"experiment_recipe_{grid}.yaml"
    return Path(grid)


def load_recipe_config(grid: str, overrides: list[str] | None = None) -> RecipeConfig:
    """The grid's config with ``key=value`` overrides applied, checked."""
    from ..config import load_config

    path = grid_path(grid)
    cfg = load_config(RecipeConfig, path, overrides)
    cfg.validate(str(path))
    return cfg


def model_tag(row: str, rnd: int) -> str:
    """The name of ``row``'s model of round ``rnd``: the row's name in round 1, ``ROW@rN`` after."""
    return row if rnd == 1 else f"{row}@r{rnd}"


def real_frames(cfg: RecipeConfig, name: str) -> tuple[list[np.ndarray], np.ndarray] | None:
    """The frames (RGB) and ground-truth poses of a real recording, or None where it is absent."""
    from ..infer import image_folder_frames, read_frames
    from ..trajectory import read_trajectory

    spec = cfg.real[name]
    folder, poses = cfg.data_path(spec.images), cfg.data_path(spec.poses)
    if not folder.is_dir() or not poses.is_file():
        return None
    frames = list(read_frames(image_folder_frames(folder)[: spec.frames]))
    if spec.crop < 1.0:
        from ..model.frames import centre_crop

        frames = centre_crop(frames, spec.crop)[0]
    gt = read_trajectory(poses).poses
    if len(gt) < len(frames):
        raise InputError(f"{len(frames)} frames but only {len(gt)} poses", poses)
    return frames, gt[: len(frames)]


