"""`pipeline study`: the DRIVE experiment over seeds, as one library call.

Per route split (split seed 0 the dataset as given, 1..N-1 its re-splits, training/study/
splits.py) and per seed a DCG run and a DRIVE run from it (with `ablation`, Table 2's loss
subsets too), each an ordinary cached `pipeline train` run on that split's dataset and image
cache, evaluated on its test split under the full grid plus the finer P1 sweep; then the
summary over the (split seed, seed) replicates (training/study/aggregate.py) with the two
baselines scored on each split's test frames. A complete study is published as `studies/<id>/`
(manifest and summary.parquet) and its rows go into the `study_summary` results table; a study
with a failing seed keeps the other seeds' rows there, names the failing runs and is not
published, so the next call (which trains only what is missing) completes it.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field, replace

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.core.distribute import LOCAL, DistributorSpec, check_spec, open_distributor
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.progress import progress_bar
from pipeline.core.workspace import Workspace, artifact_id
from pipeline.embed import cache
from pipeline.prepare import format as fmt
from pipeline.results import tables as res
from training.dcg.train import load_data
from training.evaluate.grid import EvalGrid
from training.inputs import TrainInputs, resolve_inputs
from training.settings import Settings, stage_configs
from training.study import aggregate
from training.study.baselines import baseline_metrics
from training.study.config import (
    KIND,
    PRESETS,
    SCHEMA_VERSION,
    SUMMARY_FILE,
    TEST_SPLIT,
    StudyConfig,
)
from training.study.seeds import SeedOutcome, run_seed
from training.study.splits import StudySplit, study_split

log = logging.getLogger(__name__)

LARGER_DATASET = (
    "prepare a larger one, e.g. `pipeline prepare --source synthetic --segments 64 --seconds 30 "
    "--segment-steps 120` and embed it (README: 'A study over seeds')"
)


@dataclass
class StudyResult:
    """What a study made or found: its id, seeds, rows, flags and any failing runs."""

    study_id: str
    seeds: list[SeedOutcome]
    rows: list[dict]
    flags: list[str]
    cache_hit: bool = False
    failed: list[str] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return not self.failed

    @property
    def trained(self) -> list[str]:
        """The run ids this call trained (not found in the cache)."""
        return [run for seed in self.seeds for run in seed.trained]


def check_test_routes(ws: Workspace, dataset: str, minimum: int, split_seed: int = 0) -> int:
    """The number of routes in the dataset's test split; an InputDataError under `minimum`
    naming the study's split seed (0: the dataset as given, k: its k-th re-split)."""
    folder = ws.path(fmt.KIND, dataset)
    if not fmt.split_shards(folder, TEST_SPLIT):
        raise InputDataError(
            f"dataset {dataset} (split seed {split_seed}) has no test split; {LARGER_DATASET}"
        )
    routes = len(set(fmt.read_split(folder, TEST_SPLIT, ["route_id"])["route_id"].to_pylist()))
    if routes < minimum:
        raise InputDataError(
            f"the test split of dataset {dataset} (split seed {split_seed}) has {routes} routes, "
            f"fewer than --min-test-routes {minimum}; {LARGER_DATASET}"
        )
    return routes


def study_grid(config: StudyConfig, grid: EvalGrid | None) -> EvalGrid:
    """The evaluation grid with the P1 sweep's non-zero sigmas added (sigma 0 is clean)."""
    grid = grid or EvalGrid()
    sweep = {s for s in config.sweep if s > 0}
    return replace(grid, p1=tuple(sorted(set(grid.p1) | sweep))).validate()


def _check_sigmas(ws: Workspace, inputs: TrainInputs, grid: EvalGrid) -> None:
    """Fail before any training when the image cache lacks a P1 sigma the study needs."""
    cached = {round(s, 6) for s in ws.manifest(cache.KIND, inputs.embeddings).extra["sigmas"]}
    missing = [s for s in grid.p1 if round(s, 6) not in cached]
    if missing:
        noise = ",".join(f"{s:g}" for s in grid.p1)
        lacking = ", ".join(f"{s:g}" for s in missing)
        raise UsageError(
            f"image cache {inputs.embeddings} lacks P1 sigmas {lacking}"
            f"; embed the dataset with them: pipeline embed --dataset {inputs.dataset} "
            f"--noise {noise}"
        )


def _splits(ws: Workspace, config: StudyConfig, inputs: TrainInputs) -> list[StudySplit]:
    """Every route split of the study, its re-splits made (cached) and their test routes checked."""
    splits = [study_split(ws, inputs, 0)]
    for split_seed in range(1, config.split_seeds):
        splits.append(study_split(ws, inputs, split_seed))
        check_test_routes(ws, splits[-1].inputs.dataset, config.min_test_routes, split_seed)
    return splits


def _run_seeds(
    ws: Workspace,
    config: StudyConfig,
    splits: list[StudySplit],
    grid: EvalGrid,
    spec: DistributorSpec,
) -> list[SeedOutcome]:
    """Every (split seed, seed) outcome, in that order: one job per replicate on the engine.

    A replicate whose worker the engine lost on every try comes back as a failed outcome, as
    one whose training raised does, so the study keeps the others and says it is incomplete.
    """
    outcomes: list[SeedOutcome] = []
    jobs = [
        (str(ws.root), config, split.inputs, grid, seed, split.split_seed)
        for split in splits
        for seed in range(config.seeds)
    ]
    with progress_bar("study seeds", len(jobs)) as bar, open_distributor(spec, ws.root) as engine:

        def done(outcome: SeedOutcome) -> None:
            outcomes.append(outcome)
            bar.update(0, advance=1, rate=outcome.name)

        def lost(job: tuple, error: str) -> None:
            error = f"the engine lost its worker on every try ({error})"
            seed, split_seed = job[-2:]
            done(SeedOutcome(seed, error=error, failed_run="unknown", split_seed=split_seed))

        engine.map(run_seed, jobs, on_result=done, on_failure=lost)
    return sorted(outcomes, key=lambda o: o.replicate)


def _baselines(ws: Workspace, config: StudyConfig, splits: list[StudySplit]) -> tuple[dict, dict]:
    """The baselines on each split's test frames (by split seed), and whether the models read
    the telemetry."""
    preset = PRESETS[config.preset].train_preset
    dcg, _ = stage_configs(preset, Settings(dcg=config.dcg_settings(0)), {})
    scores = {}
    for split in splits:
        train = load_data(ws, split.inputs, "train", dcg.max_steps)
        test = load_data(ws, split.inputs, TEST_SPLIT, dcg.max_steps)
        scores[split.split_seed] = baseline_metrics(train, test, dcg.targets)
    return scores, {"telemetry": dcg.telemetry == "previous"}


def _publish(
    ws: Workspace, study_id: str, splits: list[StudySplit], params: dict, result: StudyResult
) -> None:
    """Write studies/<id>/ (manifest and summary.parquet) for a complete study."""
    table = pa.Table.from_pylist(result.rows, schema=res.STUDY_SUMMARY_SCHEMA)
    inputs = splits[0].inputs.ids()
    with ws.publishing(
        KIND, study_id, inputs=inputs, parameters=params, schema_version=SCHEMA_VERSION
    ) as (staging, manifest):
        pq.write_table(table, staging / SUMMARY_FILE)
        manifest.extra = {
            "splits": {str(split.split_seed): _split_record(split, result) for split in splits},
            "flags": result.flags,
            "complete": True,
        }


def _split_record(split: StudySplit, result: StudyResult) -> dict:
    """What the manifest records of one split: its dataset, image cache, seed and runs."""
    return {
        "dataset": split.inputs.dataset,
        "embeddings": split.inputs.embeddings,
        "dataset_split_seed": split.dataset_split_seed,
        "seeds": {str(o.seed): o.runs for o in result.seeds if o.split_seed == split.split_seed},
    }


def run_study(
    ws: Workspace,
    config: StudyConfig,
    *,
    grid: EvalGrid | None = None,
    distributor: str = LOCAL,
    ray_address: str | None = None,
) -> StudyResult:
    """Train and evaluate every seed that is missing, aggregate, publish; see the module doc.

    distributor: `local` (seeds in a pool of `config.workers` processes) or `ray` (one task
    per seed on the cluster at ray_address, else $RAY_ADDRESS, else a local instance of
    `config.workers` CPUs). The engine changes no result, so it is not in the study id.
    """
    config = config.validate()
    spec = DistributorSpec(kind=distributor, workers=config.workers, address=ray_address)
    check_spec(spec)
    inputs = resolve_inputs(
        ws, dataset=config.dataset, embeddings=config.embeddings, concepts=config.concepts
    )
    check_test_routes(ws, inputs.dataset, config.min_test_routes)
    grid = study_grid(config, grid)
    _check_sigmas(ws, inputs, grid)
    splits = _splits(ws, config, inputs)
    params = {**config.id_params(), "grid": asdict(grid)}
    study_id = artifact_id(KIND, inputs.ids(), params, SCHEMA_VERSION)
    outcomes = _run_seeds(ws, config, splits, grid, spec)
    values = aggregate.seed_values(res.read_table(ws, "metrics"), outcomes)
    baselines, facts = _baselines(ws, config, splits)
    replicates = [o.replicate for o in outcomes if o.error is None]
    rows = aggregate.summary_rows(values, baselines, replicates)
    telemetry = {label: facts["telemetry"] for label in values}
    flags = aggregate.flags(values, baselines, telemetry)
    failed = [f"{o.name}: run {o.failed_run}: {o.error}" for o in outcomes if o.error]
    result = StudyResult(study_id, outcomes, [{"study_id": study_id, **r} for r in rows], flags)
    result.failed = failed
    res.replace_rows(ws, "study_summary", result.rows)  # publish holds the results lock
    if result.complete:
        result.cache_hit = ws.exists(KIND, study_id)
        _publish(ws, study_id, splits, params, result)
    else:
        log.warning("study %s is incomplete: %d seeds failed", study_id, len(failed))
    return result
