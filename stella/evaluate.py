"""``stella evaluate``: a crater detector judged end to end on a dataset, as the paper does.

Stages, each writing into the run folder with its manifest (docs/conventions.md):

1. ``dataset`` (only with ``orbit_days``): the first days of the CRESENT-365 orbit, rendered with
   ground truth (checkpoint detector) or ground truth only (simulated detector);
2. ``detect``: the checkpoint's Mask R-CNN -> ellipses (``detections.parquet``) and its CDA
   metrics (``cda_metrics.json``, the paper's Table 3), both from one network run per image
   (resumable part files), or the paper's geometry-only setting:
   ground truth with noise, spurious and missed detections;
3. ``priors``: the true poses perturbed within 11 km / 0.02 deg (``priors.parquet``);
4. ``locate``: STELLA-core, with ``core-X`` rows for every X of ``min_inliers``; or, with
   ``prior: sequential``, ``fixed-locate`` / ``fixed-od`` / ``fixed-metrics`` (the fixed prior's
   run, into ``fixed/``, for the comparison) and ``sequential``: the images in time order, each
   with the prior that STELLA-OD predicts from the earlier fixes (:mod:`stella.sequential`);
5. ``od``: STELLA-OD from the fixes of ``od_method``, propagated to every epoch;
6. ``metrics``: ``metrics.json`` (per method: counts, mean/median/std/rms of each error);
7. ``report``: ``report.md`` and a self-contained ``report.html`` with the tables and plots.

A stage is skipped when ``stages.json`` records the same key (hashes of its input files and its
settings) and its outputs exist, so a killed evaluation restarts where it stopped and a second
run with another OD setting redoes only the OD and what follows it.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

# The stages' work as module attributes, looked up when a stage runs (as the imports inside the
# stage runner did before; a test stops a run by patching ``stella.scoring.write_metrics``).
import stella.datasets
import stella.locate
import stella.od.tables
import stella.report
import stella.scoring
import stella.sequential
from datagen.config import load_orbit_config
from stella.config import bounded, load_config, to_mapping
from stella.errors import ConfigError, InputError, StellaError
from stella.io import atomic_write_json, check_output_outside_inputs, read_json, sha256_file
from stella.io.dataset import Dataset
from stella.io.runner import check_runner_options, hold_output
from stella.io.schema import CATALOGUE
from stella.locate import LocateConfig
from stella.od.api import ODConfig
from stella.sequential import SequentialSettings
from stella.simulate import DetectionNoise
from stella.types import PRIOR_SIGMA_ATT_DEG, PRIOR_SIGMA_POS_M

SIMULATED = "simulated"
REPO_CONFIGS = Path(__file__).resolve().parents[1] / "configs"
STAGES_FILE = "stages.json"
#: Holds the lock of a run folder while an evaluation runs in it (:func:`stella.io.runner.hold_output`).
LOCK_DIR = ".evaluate.lock"


@dataclass(frozen=True)
class SimulatedDetections:
    """The paper's geometry-only setting: ground truth with noise, spurious and missed craters."""

    noise_px: float = bounded(1.0, ge=0)
    outlier_fraction: float = bounded(0.2, ge=0, lt=0.95)
    miss_fraction: float = bounded(0.2, ge=0, lt=0.95)
    seed: int = bounded(0, ge=0)


@dataclass(frozen=True)
class PriorSettings:
    """Prior poses: each true pose perturbed uniformly within these bounds (the paper's 11 km / 0.02 deg)."""

    sigma_pos_m: float = bounded(PRIOR_SIGMA_POS_M, ge=0)
    sigma_att_deg: float = bounded(PRIOR_SIGMA_ATT_DEG, ge=0)
    seed: int = bounded(0, ge=0)


@dataclass(frozen=True)
class EvaluateConfig:
    """Everything ``stella evaluate`` runs with (``configs/evaluate.yaml``)."""

    simulated: SimulatedDetections = field(default_factory=SimulatedDetections)
    priors: PriorSettings = field(default_factory=PriorSettings)
    #: ``core-X`` rows for each X (the paper's safeguard; X = 3..10 gives the ablation plot).
    min_inliers: tuple[int, ...] = bounded((3, 4, 5, 6, 7, 8, 9, 10), ge=1)
    #: The estimates method whose fixes feed STELLA-OD (the paper: STELLA-core-6).
    od_method: str = "core-6"
    #: Detector confidence threshold (null: the checkpoint's best-F1 threshold).
    detector_threshold: float | None = bounded(None, ge=0, le=1)
    #: Image-pyramid levels of the detections (``stella detect --pyramid``; 1: the image as it is).
    #: The detector's metrics in the report stay those of its finest level.
    detector_pyramid: int = bounded(1, ge=1, le=8)
    #: One confidence threshold per pyramid level, finest first (``stella detect --level-thresholds``;
    #: null: ``detector_threshold`` at every level). The first is the finest level's, and so the
    #: detector metrics'; it replaces ``detector_threshold``, which must then be null.
    detector_level_thresholds: tuple[float, ...] | None = bounded(None, ge=0, le=1)
    #: Semi-major axis (px at a level) from which the pyramid leaves a crater to the next coarser
    #: level (``stella detect --handoff``; null: ``training.tiles.PYRAMID_HANDOFF_PX``, 11.3 px).
    detector_handoff_px: float | None = bounded(None, ge=2, le=256)
    locate: LocateConfig = field(default_factory=LocateConfig)
    od: ODConfig = field(default_factory=ODConfig)
    #: STELLA-OD: ``auto`` runs it on orbit datasets only (random poses have no orbit to fit).
    run_od: Literal["auto", "always", "never"] = "auto"
    #: Images drawn in the report's worst-images panel.
    worst_images: int = bounded(4, ge=0, le=100)
    #: Prior poses: ``fixed`` (the paper: the truth perturbed within ``priors``) or ``sequential``
    #: (positions predicted by STELLA-OD from the earlier images' fixes; ``stella evaluate --prior``).
    prior: Literal["fixed", "sequential"] = "fixed"
    sequential: SequentialSettings = field(default_factory=SequentialSettings)
    #: World of the ``--orbit-days`` renders and labels (docs/world.md): ``legacy`` or ``moon`` (every
    #: crater size and state of decay; the labels of craters the catalogue does not hold are kept for
    #: the detector's metrics, navigation uses the catalogue's). ``moon`` since issue 22; ``legacy`` is the
    #: world of the first releases (fresh bowls of D >= 2 km only) and of ``checkpoints/cda_cpu.pt``.
    world: Literal["legacy", "moon"] = "moon"
    #: Octaves of the moon world's highland relief in those renders (``catalogue.synthetic.highland_octaves``;
    #: null: the world's default, 6). ``configs/evaluate.yaml`` sets 4, the relief ``checkpoints/cda_cpu_moon.pt``
    #: was trained on (README, "Datasets"). No effect on the legacy world.
    highland_octaves: int | None = bounded(None, ge=1, le=8)
    #: The moon world's crater sizes in those renders are rim crests (``catalogue.synthetic.crest_rims``;
    #: docs/world.md, "Rim crests"): true for a detector trained on that world. No effect on the legacy world.
    crest_rims: bool = False

    def validate(self) -> None:
        """Refuse a config without ``min_inliers`` or with an ``od_method`` that is none of its rows.

        Returns
        -------
        None
            Raises :class:`stella.errors.ConfigError` naming the field.
        """
        if not self.min_inliers:
            raise ConfigError("field 'min_inliers', value []: needs at least one X (the core-X rows)")
        if self.prior not in ("fixed", "sequential"):
            raise ConfigError(f"field 'prior', value {self.prior!r}: must be one of fixed, sequential")
        valid = {"core"} | {f"core-{x}" for x in self.min_inliers}
        if self.od_method not in valid:
            raise ConfigError(f"field 'od_method', value {self.od_method!r}: must be one of "
                              f"{', '.join(sorted(valid))}")
        levels = self.detector_level_thresholds
        if levels is not None:
            if len(levels) != self.detector_pyramid:
                raise ConfigError(f"field 'detector_level_thresholds', value {list(levels)}: needs one threshold per "
                                  f"pyramid level (detector_pyramid: {self.detector_pyramid})")
            if self.detector_threshold is not None:
                raise ConfigError(f"field 'detector_threshold', value {self.detector_threshold!r}: must be null "
                                  "with detector_level_thresholds (whose first value is the finest level's)")


def load_evaluate_config(path: str | Path | None, overrides: Sequence[str] = ()) -> EvaluateConfig:
    """The :class:`EvaluateConfig` of a YAML file with ``key=value`` overrides.

    Parameters
    ----------
    path : str, Path or None
        The YAML file (``configs/evaluate.yaml``); None: the defaults.
    overrides : sequence of str
        ``dotted.key=value`` overrides applied on top.

    Returns
    -------
    EvaluateConfig
        The validated config.
    """
    return load_config(EvaluateConfig, path, overrides)


# -- stage bookkeeping -----------------------------------------------------------------------------

def _hash_files(paths: dict[str, Path]) -> dict[str, str | None]:
    """The SHA-256 of each file by name (None for a path that is no file)."""
    return {name: (sha256_file(p) if Path(p).is_file() else None) for name, p in paths.items()}


def stage_key(settings: Any, inputs: dict[str, Path]) -> str:
    """Hash of a stage's settings and its input files' contents.

    Parameters
    ----------
    settings : Any
        The stage's settings (JSON-serialisable; other values by ``str``).
    inputs : dict of str to Path
        The stage's input files by name (a missing file hashes as None).

    Returns
    -------
    str
        The hex SHA-256 of both: the same key means the stage's output can be reused.
    """
    text = json.dumps({"settings": settings, "inputs": _hash_files(inputs)}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class StageLog:
    """``stages.json`` of a run folder: each stage's key, outputs and wall time."""

    path: Path
    stages: dict[str, dict] = field(default_factory=dict)

    @classmethod
    def open(cls, run_dir: Path) -> "StageLog":
        """The stage log of a run folder (empty when it has no ``stages.json``).

        Parameters
        ----------
        run_dir : Path
            The run folder.

        Returns
        -------
        StageLog
            Its ``stages.json``, read.
        """
        path = run_dir / STAGES_FILE
        stages = read_json(path) if path.is_file() else {}
        return cls(path, stages if isinstance(stages, dict) else {})

    def run(self, name: str, key: str, outputs: Sequence[Path], work: Callable[[], Any],
            echo: Callable[[str], None]) -> bool:
        """Run ``work`` unless the stage is recorded with ``key`` and its outputs exist. True if it ran.

        Parameters
        ----------
        name : str
            The stage (``detect``, ``priors``, ...).
        key : str
            :func:`stage_key` of the stage's settings and inputs.
        outputs : sequence of Path
            The files the stage writes; all must exist for a reuse.
        work : callable
            Runs the stage (no arguments).
        echo : callable
            Gets one line when the stage is reused, starts and ends.

        Returns
        -------
        bool
            True if ``work`` ran (and the stage was recorded), False if reused.
        """
        record = self.stages.get(name)
        if record and record.get("key") == key and all(Path(p).exists() for p in outputs):
            echo(f"[{name}] up to date ({record.get('wall_s', 0):.1f} s when run), reused")
            return False
        echo(f"[{name}] running")
        started = time.perf_counter()
        work()
        wall = time.perf_counter() - started
        self.stages[name] = {"key": key, "outputs": [str(p) for p in outputs], "wall_s": wall,
                             "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        atomic_write_json(self.path, self.stages)
        echo(f"[{name}] done in {wall:.1f} s")
        return True

    def forget(self, name: str) -> None:
        """Drop a stage's record (and write ``stages.json`` at once) before another stage overwrites its output.

        Parameters
        ----------
        name : str
            The stage whose output is about to be replaced (nothing happens when it has no record).
        """
        if self.stages.pop(name, None) is not None:
            atomic_write_json(self.path, self.stages)


# -- the dataset stage -------------------------------------------------------------------------------

def _orbit_dataset(run_dir: Path, days: float, rendered: bool, workers: int, executor: str,
                   ray_address: str | None, progress: bool, log: StageLog, echo,
                   device: str = "cpu", world: str = "legacy",
                   highland_octaves: int | None = None, crest_rims: bool = False) -> tuple[Path, bool]:
    """The first ``days`` of the CRESENT-365 orbit as a dataset folder under the run folder
    (and whether it was built now)."""
    from datagen.dataset import build_dataset, load_dataset_config, orbit_poses, world_overrides  # heavy: torch

    if not days > 0:
        raise InputError(f"--orbit-days, value {days!r}: must be positive")
    folder = run_dir / "dataset"
    config_path = REPO_CONFIGS / "cresent365_dataset.yaml"
    orbit_path = REPO_CONFIGS / "cresent365.yaml"
    in_world = world_overrides(world)
    if world == "moon" and highland_octaves is not None:
        in_world.append(f"catalogue.synthetic.highland_octaves={int(highland_octaves)}")
    if world == "moon" and crest_rims:
        in_world.append("catalogue.synthetic.crest_rims=true")
    base = load_dataset_config(config_path, in_world)
    inputs = {"config": config_path, "orbit": orbit_path}
    if base.catalogue.path is None:  # the world's own catalogue (its rim heights depend on the world's terrain)
        from catalogue_tools.build import synthetic_catalogue_path

        inputs["catalogue"] = synthetic_catalogue_path(base.catalogue.synthetic, progress=False, world=base.masks.world)
    key = stage_key({"days": days, "rendered": rendered, "config": to_mapping(base)}, inputs)
    outputs = [folder / "poses.parquet", folder / "gt_ellipses.parquet", folder / "camera.json"]
    if rendered:
        outputs.append(folder / "annotations.json")

    def work() -> None:
        table, _, _ = orbit_poses(base, folder, progress)  # the whole orbit, reused by build_dataset
        et = table.column("et_s").to_numpy()
        limit = int(np.count_nonzero(et < et[0] + days * 86400.0))
        overrides = [*in_world, f"limit={limit}"] + ([] if rendered else ["masks.coco_masks=false"])
        config = load_dataset_config(config_path, overrides)
        build_dataset(config, folder, workers=workers, executor=executor, ray_address=ray_address,
                      progress=progress, config_path=config_path, render=rendered, device=device)

    ran = log.run("dataset", key, outputs, work, echo)
    return folder, ran


def is_orbit_dataset(dataset: Dataset) -> bool:
    """Whether the poses of a dataset are epochs of one orbit (``datagen orbit`` or an orbit dataset).

    Parameters
    ----------
    dataset : Dataset
        The dataset folder.

    Returns
    -------
    bool
        True if its manifest says its poses come from an orbit.
    """
    manifest = dataset.manifest
    return (manifest.get("poses") or {}).get("source") == "orbit" or manifest.get("stage") == "datagen orbit"


def dataset_catalogue(dataset: Dataset) -> Path:
    """The catalogue of a dataset folder: its ``catalogue.parquet``, else the manifest's path.

    Parameters
    ----------
    dataset : Dataset
        The dataset folder.

    Returns
    -------
    Path
        The catalogue file; :class:`stella.errors.InputError` if there is none.
    """
    local = dataset.path("catalogue.parquet")
    if local.is_file():
        return local
    path = (dataset.manifest.get("catalogue") or {}).get("path")
    if path and Path(path).is_file():
        return Path(path)
    raise InputError(f"{dataset.root}: no catalogue.parquet and no catalogue path in manifest.json "
                     "(pass --catalogue)")


# -- the evaluation ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EvaluationRun:
    """What :func:`evaluate` left in the run folder."""

    run_dir: Path
    metrics: dict
    report_md: Path
    report_html: Path
    stages_run: list[str]


def evaluate(run_dir: str | Path, detector: str, config: EvaluateConfig, dataset_dir: str | Path | None = None,
             orbit_days: float | None = None, catalogue: str | Path | None = None, workers: int = 1,
             executor: str = "process", ray_address: str | None = None, device: str = "cpu",
             progress: bool = True, echo: Callable[[str], None] = print) -> EvaluationRun:
    """Judge a detector end to end: detect -> priors -> locate -> OD -> metrics -> report.

    The driver: the inputs checked (:func:`_check_inputs`) before the run folder is made, the run
    folder held, then the stages (:func:`_evaluate_stages`).

    Parameters
    ----------
    run_dir : str or Path
        the run folder (every stage's output, ``stages.json``, the report).
    detector : str
        a ``train cda`` checkpoint path, or ``"simulated"`` (the geometry-only setting).
    config : EvaluateConfig
        the resolved :class:`EvaluateConfig`.
    dataset_dir : str or Path, optional
        a dataset folder (poses, camera, ground truth; images for a checkpoint).
    orbit_days : float, optional
        instead of ``dataset_dir``, build the first days of the CRESENT-365 orbit in
        ``run_dir/dataset`` (rendered for a checkpoint, ground truth only for ``simulated``).
    catalogue : str or Path, optional
        the catalogue (default: the dataset's).
    workers, executor, ray_address : int, str, str or None
        :func:`stella.io.runner.run_items` for rendering, detection and location.
    device : str
        ``cpu`` or ``cuda``: detection, and the rendering of an ``orbit_days`` dataset.
    progress : bool
        show progress bars.
    echo : callable
        prints one line per stage (run or reused).

    Returns
    -------
    EvaluationRun
        the run folder, the metrics per method (position error m and surface error m
        against the true poses in ``MOON_FIXED``, angular error deg, runtime s), the report files
        and the stages that ran.
    """
    run = Path(run_dir)
    _check_inputs(run, detector, dataset_dir, orbit_days, catalogue, workers, executor, device)
    created = not run.exists()
    try:
        with hold_output(run / LOCK_DIR, output=run):  # one live evaluation per run folder
            return _evaluate_stages(run, detector, config, dataset_dir, orbit_days, catalogue, workers, executor,
                                    ray_address, device, progress, echo)
    except StellaError:
        if created and run.is_dir() and not any(run.iterdir()):
            run.rmdir()  # a refused run leaves no empty --out folder behind
        raise


def _check_inputs(run: Path, detector: str, dataset_dir, orbit_days, catalogue, workers: int, executor: str,
                  device: str) -> None:
    """Everything of :func:`evaluate`'s arguments that can be checked, checked before the run folder is made."""
    if run.exists() and not run.is_dir():
        raise InputError(f"--out, {str(run)!r}: exists and is not a folder (--out names the run folder)")
    check_runner_options(workers, executor)
    if device not in ("cpu", "cuda"):
        raise InputError(f"--device, {device!r}: expected cpu or cuda")
    simulated = detector == SIMULATED
    checkpoint = None if simulated else Path(detector)
    if checkpoint is not None:
        if not checkpoint.is_file():
            raise InputError(f"{checkpoint}: checkpoint not found (--checkpoint takes a .pt file or 'simulated')")
        from training.checkpoint import load_checkpoint  # heavy, optional: torch, for a checkpoint detector only

        load_checkpoint(checkpoint)  # refuse a bad checkpoint before any work
    if (dataset_dir is None) == (orbit_days is None):
        raise InputError("--dataset / --orbit-days: give exactly one of them")
    if orbit_days is not None:
        check_orbit_days(orbit_days)
    if catalogue is not None:
        check_catalogue_file(catalogue, "--catalogue")
    inputs: dict[str, Any] = {"--checkpoint": checkpoint, "--catalogue": catalogue}
    if dataset_dir is not None:
        checked = check_dataset(Dataset(dataset_dir), checkpoint is not None, catalogue)
        inputs.update({f"--dataset {name}": path for name, path in checked.items()})
    check_output_outside_inputs(run, inputs, "--out", "dir")


def check_orbit_days(orbit_days: float, config_path: Path | None = None) -> float:
    """``orbit_days`` when the orbit config (``cresent365.yaml`` through the dataset config) covers
    that many days, else one line naming ``--orbit-days`` and the days covered.

    Parameters
    ----------
    orbit_days : float
        The days asked for (d).
    config_path : Path, optional
        The dataset config naming the orbit config (default ``configs/cresent365_dataset.yaml``).

    Returns
    -------
    float
        ``orbit_days`` as a float (d); :class:`stella.errors.InputError` if not positive or not covered.
    """
    from datagen.dataset import load_dataset_config  # heavy, optional: datagen.dataset imports torch

    days = float(orbit_days)
    if not (np.isfinite(days) and days > 0):
        raise InputError(f"--orbit-days, {orbit_days!r}: must be a positive number of days")
    config_path = config_path or REPO_CONFIGS / "cresent365_dataset.yaml"
    orbit_path = Path(load_dataset_config(config_path).poses.orbit_config)
    covered = float(load_orbit_config(orbit_path).schedule.duration_days)
    if days > covered:
        raise InputError(f"--orbit-days, {orbit_days!r}: the orbit of {orbit_path.name} covers "
                         f"{covered:g} days (schedule.duration_days)")
    return days


def check_catalogue_file(path: str | Path, flag: str | None = "--catalogue") -> Path:
    """A catalogue file that is a Parquet table with the catalogue's columns (read: the schema only).

    The error names ``flag`` and the path (or the path alone when ``flag`` is None).

    Parameters
    ----------
    path : str or Path
        The catalogue file.
    flag : str, optional
        The command-line flag that gave it (for the error message).

    Returns
    -------
    Path
        ``path``; :class:`stella.errors.InputError` if missing, not Parquet or without a catalogue column.
    """
    path = Path(path)
    where = f"{flag}, {str(path)!r}" if flag else str(path)
    if not path.is_file():
        raise InputError(f"{where}: catalogue not found")
    try:
        names = pq.read_schema(path).names
    except (pa.ArrowInvalid, OSError) as exc:
        raise InputError(f"{where}: not a Parquet catalogue ({' '.join(str(exc).split())})") from None
    missing = [name for name in CATALOGUE.required if name not in names]
    if missing:
        raise InputError(f"{path}: column '{missing[0]}': missing (not a catalogue.parquet)")
    return path


def check_dataset(dataset: Dataset, with_images: bool, catalogue: str | Path | None = None) -> dict[str, Path]:
    """The dataset files an evaluation reads, checked before any stage runs.

    Poses, camera and ground truth must be there and valid; the catalogue found; with
    ``with_images`` (a checkpoint detector), every image whole, within the pixel limit and of
    the camera's size, and ``annotations.json`` with sound RLE masks. Returns the files by name.

    Parameters
    ----------
    dataset : Dataset
        The dataset folder.
    with_images : bool
        Check the images and annotations too (a checkpoint detector).
    catalogue : str or Path, optional
        The catalogue given on the command line; None: the dataset's is found and checked.

    Returns
    -------
    dict of str to Path
        The files read by name (``poses.parquet``, ``camera.json``, ``gt_ellipses.parquet`` and
        ``catalogue.parquet``, ``annotations.json``, ``images`` where checked).
    """
    from stella.detect import dataset_image_size, images_key, images_of_dataset  # heavy, optional: torch

    files = {name: dataset.require(name) for name in ("poses.parquet", "camera.json", "gt_ellipses.parquet")}
    _ = dataset.poses, dataset.camera  # read and validated now, not in a later stage
    if catalogue is None:
        files["catalogue.parquet"] = check_catalogue_file(dataset_catalogue(dataset), None)
    if with_images:
        items = images_of_dataset(dataset)
        if not items:
            raise InputError(f"{dataset.images_dir}: the dataset has no images")
        images_key(items, dataset_image_size(dataset))
        files["annotations.json"] = dataset.require("annotations.json")
        _ = dataset.annotations  # its RLE masks checked
        files["images"] = dataset.images_dir
    return files


@dataclass
class _RunState:
    """What the stages of one evaluation share: the run folder, its settings, its stage log and the
    dataset's files (set by :func:`_dataset_stage`)."""

    run: Path
    detector: str
    config: EvaluateConfig
    workers: int
    executor: str
    ray_address: str | None
    device: str
    progress: bool
    echo: Callable[[str], None]
    log: StageLog
    ran: list[str] = field(default_factory=list)
    dataset: Dataset | None = None
    poses_path: Path | None = None
    camera_path: Path | None = None
    gt_path: Path | None = None
    catalogue_path: Path | None = None
    with_od: bool = False

    @property
    def simulated(self) -> bool:
        """Whether the detector is the geometry-only simulation."""
        return self.detector == SIMULATED

    @property
    def checkpoint(self) -> Path | None:
        """The checkpoint of a checkpoint detector (None when simulated)."""
        return None if self.simulated else Path(self.detector)

    @property
    def detections(self) -> Path:
        """``detections.parquet`` of the run."""
        return self.run / "detections.parquet"

    @property
    def cda_metrics(self) -> Path:
        """``cda_metrics.json`` of the run."""
        return self.run / "cda_metrics.json"

    @property
    def priors(self) -> Path:
        """``priors.parquet`` of the run."""
        return self.run / "priors.parquet"

    @property
    def estimates(self) -> Path:
        """``estimates.parquet`` of the run."""
        return self.run / "estimates.parquet"

    @property
    def od(self) -> Path:
        """``od.parquet`` of the run."""
        return self.run / "od.parquet"

    @property
    def metrics_path(self) -> Path:
        """``metrics.json`` of the run."""
        return self.run / "metrics.json"

    @property
    def report_md(self) -> Path:
        """``report.md`` of the run."""
        return self.run / "report.md"

    @property
    def report_html(self) -> Path:
        """``report.html`` of the run."""
        return self.run / "report.html"

    def stage(self, name: str, key: str, outputs: Sequence[Path], work: Callable[[], Any]) -> None:
        """One stage through the stage log; its name noted in ``ran`` when it ran."""
        if self.log.run(name, key, outputs, work, self.echo):
            self.ran.append(name)


def _evaluate_stages(run: Path, detector: str, config: EvaluateConfig, dataset_dir, orbit_days, catalogue,
                     workers: int, executor: str, ray_address: str | None, device: str, progress: bool,
                     echo: Callable[[str], None]) -> EvaluationRun:
    """The stages of :func:`evaluate`, its inputs checked and the run folder held."""
    run.mkdir(parents=True, exist_ok=True)
    state = _RunState(run=run, detector=detector, config=config, workers=workers, executor=executor,
                      ray_address=ray_address, device=device, progress=progress, echo=echo, log=StageLog.open(run))
    _dataset_stage(state, dataset_dir, orbit_days, catalogue)
    state.with_od = _wants_od(state)
    _check_prior_mode(state)
    _detect_stage(state)
    _priors_stage(state)
    if config.prior == "sequential":
        _fixed_reference_stages(state)
        _sequential_stage(state)
    else:
        _locate_stage(state)
    _od_stage(state)
    metrics = _metrics_stage(state)
    _report_stage(state)
    _write_summary(state)
    return EvaluationRun(run_dir=run, metrics=metrics, report_md=state.report_md, report_html=state.report_html,
                         stages_run=state.ran)


def _dataset_stage(state: _RunState, dataset_dir, orbit_days, catalogue) -> None:
    """The dataset (built first with ``orbit_days``) and its files, set on ``state``."""
    if orbit_days is not None:
        dataset_dir, built = _orbit_dataset(state.run, float(orbit_days), not state.simulated, state.workers,
                                            state.executor, state.ray_address, state.progress, state.log,
                                            state.echo, device=state.device, world=state.config.world,
                                            highland_octaves=state.config.highland_octaves,
                                            crest_rims=state.config.crest_rims)
        if built:
            state.ran.append("dataset")
        check_dataset(Dataset(dataset_dir), not state.simulated, catalogue)
    dataset = Dataset(dataset_dir)
    state.dataset = dataset
    state.poses_path = dataset.require("poses.parquet")
    state.camera_path = dataset.require("camera.json")
    state.gt_path = dataset.require("gt_ellipses.parquet")
    state.catalogue_path = Path(catalogue) if catalogue is not None else dataset_catalogue(dataset)


def _detect_stage(state: _RunState) -> None:
    """``detect``: :func:`_simulated_detect_stage` or :func:`_checkpoint_detect_stage`."""
    if state.simulated:
        _simulated_detect_stage(state)
    else:
        _checkpoint_detect_stage(state)


def _simulated_detect_stage(state: _RunState) -> None:
    """``detect``, the geometry-only setting: ground truth with noise, spurious and missed detections."""
    config = state.config
    noise = DetectionNoise(noise_px=config.simulated.noise_px, outlier_fraction=config.simulated.outlier_fraction,
                           miss_fraction=config.simulated.miss_fraction)
    key = stage_key({"detector": SIMULATED, **to_mapping(config.simulated)},
                    {"gt": state.gt_path, "poses": state.poses_path})
    state.stage("detect", key, [state.detections], lambda: stella.datasets.simulate_dataset_detections(
        state.dataset.root, state.detections, noise, config.simulated.seed))


def _checkpoint_detect_stage(state: _RunState) -> None:
    """``detect`` with a checkpoint: detections and CDA metrics from one network run per image."""
    # heavy, optional: stella.detect and training.inference import torch (a checkpoint detector only)
    from stella.detect import MIN_SEMI_MINOR_PX, dataset_image_size, evaluate_and_detect, images_key, images_of_dataset
    from training.inference import ELLIPSE_FIT  # heavy, optional: torch

    config, dataset, checkpoint = state.config, state.dataset, state.checkpoint
    items = images_of_dataset(dataset)
    annotations = dataset.require("annotations.json")
    # The images by content (an image rewritten in place is a new input), and every setting.
    key = stage_key({"detector": "checkpoint", "threshold": config.detector_threshold, "device": state.device,
                     "ellipse_fit": ELLIPSE_FIT, "min_semi_minor_px": MIN_SEMI_MINOR_PX,
                     "images": images_key(items, dataset_image_size(dataset)),
                     **({"pyramid": config.detector_pyramid} if config.detector_pyramid > 1 else {}),
                     **({"level_thresholds": list(config.detector_level_thresholds)}
                        if config.detector_level_thresholds is not None else {}),
                     **({"handoff_px": config.detector_handoff_px} if config.detector_handoff_px is not None else {})},
                    {"checkpoint": checkpoint, "annotations": annotations, "poses": state.poses_path,
                     "camera": state.camera_path})

    def work() -> None:
        """The detections and the CDA metrics, written; no crater at all is an error."""
        # One network run per image gives both the detections (as `stella detect` writes them)
        # and the detector's metrics against the annotations.
        report = evaluate_and_detect(checkpoint, dataset.root, state.detections, cda_out=state.cda_metrics,
                                     threshold=config.detector_threshold, device=state.device,
                                     progress=state.progress, workers=state.workers, executor=state.executor,
                                     ray_address=state.ray_address, source=str(dataset.root),
                                     pyramid=config.detector_pyramid,
                                     level_thresholds=config.detector_level_thresholds,
                                     handoff_px=config.detector_handoff_px)
        found = report["detect"]
        if found["detections"] == 0:
            raise InputError(f"{checkpoint}: the detector found no crater in {found['images']} images of "
                             f"{dataset.root} at threshold {found['threshold']:.2f}")

    state.stage("detect", key, [state.detections, state.cda_metrics], work)


def _priors_stage(state: _RunState) -> None:
    """``priors``: the true poses perturbed within the configured bounds."""
    settings = state.config.priors
    key = stage_key(to_mapping(settings), {"poses": state.poses_path})
    state.stage("priors", key, [state.priors], lambda: stella.datasets.make_dataset_priors(
        state.dataset.root, state.priors, settings.sigma_pos_m, settings.sigma_att_deg, settings.seed))


def _locate_key(state: _RunState) -> str:
    """The key of STELLA-core with the fixed prior: its settings, the detections, priors, catalogue, camera."""
    config = state.config
    return stage_key({"locate": to_mapping(config.locate), "min_inliers": list(config.min_inliers)},
                     {"detections": state.detections, "priors": state.priors, "catalogue": state.catalogue_path,
                      "camera": state.camera_path})


def _locate_stage(state: _RunState, out: Path | None = None, name: str = "locate") -> None:
    """``locate``: STELLA-core on the detections and fixed priors, with the ``core-X`` rows (into ``out``)."""
    config, out = state.config, out or state.estimates

    def work() -> None:
        if out == state.estimates:
            state.log.forget("sequential")  # its estimates.parquet is about to be replaced
        stella.locate.locate_files(state.detections, state.priors, state.catalogue_path, state.camera_path, out,
                                   config=config.locate, min_inliers=config.min_inliers, workers=state.workers,
                                   progress=state.progress, executor=state.executor, ray_address=state.ray_address)

    state.stage(name, _locate_key(state), [out], work)


def _check_prior_mode(state: _RunState) -> None:
    """``prior: sequential`` needs epochs of one orbit (the OD predicts the priors)."""
    if state.config.prior == "sequential" and not state.with_od:
        raise InputError(f"--prior, 'sequential': the poses of {state.dataset.root} are not epochs of one orbit "
                         "(STELLA-OD predicts the priors; set run_od=always to force it)")


def _fixed_reference_stages(state: _RunState) -> None:
    """The fixed prior's run beside a sequential one, into ``fixed/``: locate, OD and metrics."""
    folder = state.run / "fixed"
    folder.mkdir(exist_ok=True)
    estimates, od, metrics = folder / "estimates.parquet", folder / "od.parquet", folder / "metrics.json"
    _locate_stage(state, estimates, "fixed-locate")
    if state.with_od:
        state.stage("fixed-od", _od_key(state, estimates), [od], lambda: stella.od.tables.run_od_files(
            estimates, state.poses_path, od, method=state.config.od_method, config=state.config.od))
    scored = [estimates, od] if state.with_od else [estimates]
    key = stage_key({"with_od": state.with_od}, {"estimates": estimates, "od": od, "poses": state.poses_path})
    state.stage("fixed-metrics", key, [metrics], lambda: stella.scoring.write_metrics(scored, state.poses_path,
                                                                                      metrics))


def _sequential_stage(state: _RunState) -> None:
    """``sequential``: STELLA-core image after image with the OD-predicted priors (``estimates.parquet``)."""
    config = state.config
    key = stage_key({"locate": to_mapping(config.locate), "min_inliers": list(config.min_inliers),
                     "od": to_mapping(config.od), "method": config.od_method,
                     "sequential": to_mapping(config.sequential)},
                    {"detections": state.detections, "priors": state.priors, "poses": state.poses_path,
                     "catalogue": state.catalogue_path, "camera": state.camera_path})

    def work() -> None:
        state.log.forget("locate")  # its estimates.parquet is about to be replaced
        stella.sequential.sequential_files(state.detections, state.priors, state.poses_path, state.catalogue_path,
                                           state.camera_path, state.estimates, config=config.locate,
                                           od_config=config.od, settings=config.sequential,
                                           min_inliers=config.min_inliers, method=config.od_method,
                                           progress=state.progress)

    state.stage("sequential", key, [state.estimates, state.run / "priors.sequential.parquet"], work)


def _wants_od(state: _RunState) -> bool:
    """Whether STELLA-OD runs: ``run_od`` always, or auto on an orbit dataset."""
    run_od = state.config.run_od
    return run_od == "always" or (run_od == "auto" and is_orbit_dataset(state.dataset))


def _od_key(state: _RunState, estimates: Path) -> str:
    """The key of STELLA-OD on an estimates file: the OD settings, the method, the estimates and epochs."""
    return stage_key({"od": to_mapping(state.config.od), "method": state.config.od_method},
                     {"estimates": estimates, "poses": state.poses_path})


def _od_stage(state: _RunState) -> None:
    """``od``: STELLA-OD from the fixes of ``od_method``, or skipped (its record and output removed)
    when the poses are no orbit; sets ``state.with_od``."""
    config = state.config
    state.with_od = _wants_od(state)
    if state.with_od:
        state.stage("od", _od_key(state, state.estimates), [state.od], lambda: stella.od.tables.run_od_files(
            state.estimates, state.poses_path, state.od, method=config.od_method, config=config.od))
    else:
        state.echo("[od] skipped: the poses are not epochs of one orbit (set run_od=always to force it)")
        state.log.stages.pop("od", None)
        if state.od.exists():
            state.od.unlink()


def _metrics_stage(state: _RunState) -> dict:
    """``metrics``: ``metrics.json`` of the estimates (and OD); returns its metrics per method."""
    scored = [state.estimates, state.od] if state.with_od else [state.estimates]
    key = stage_key({"with_od": state.with_od}, {"estimates": state.estimates, "od": state.od,
                                                  "poses": state.poses_path})
    state.stage("metrics", key, [state.metrics_path], lambda: stella.scoring.write_metrics(
        scored, state.poses_path, state.metrics_path))
    return read_json(state.metrics_path)["methods"]


def _report_stage(state: _RunState) -> None:
    """``report``: ``report.md`` and ``report.html``."""
    fixed = state.run / "fixed"
    key = stage_key({"worst_images": state.config.worst_images, "detector": state.detector, "report_version": 2,
                     "prior": state.config.prior},
                    {"metrics": state.metrics_path, "estimates": state.estimates, "od": state.od,
                     "detections": state.detections, "cda": state.cda_metrics,
                     "truth": state.run / "detections.truth.parquet", "gt": state.gt_path,
                     "fixed_metrics": fixed / "metrics.json", "fixed_estimates": fixed / "estimates.parquet",
                     "sequential_priors": state.run / "priors.sequential.parquet"})
    state.stage("report", key, [state.report_md, state.report_html], lambda: stella.report.write_report(
        state.run, state.dataset, state.detector, state.config, state.catalogue_path, state.log.stages))


def _write_summary(state: _RunState) -> None:
    """``evaluate.json``: the detector, dataset, config and every stage's record."""
    atomic_write_json(state.run / "evaluate.json", {"detector": state.detector, "dataset": str(state.dataset.root),
                                                    "config": to_mapping(state.config), "stages": state.log.stages})
