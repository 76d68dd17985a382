"""The names of everything in a study folder (``covpr bench --out OUT``), in one place::

    OUT/bench.json                  the resolved preset (a rerun with another preset is refused)
    OUT/stages/<stage>.json         the stamp of a finished stage (its wall time and info)
    OUT/runs/<run>/                 a training run (config.toml, log.jsonl, checkpoints/, metrics.json; gates.json)
    OUT/evals/<run>/<role>/         an evaluation (metrics.json, per_query.jsonl, extra_hits.jsonl.gz, ranked.npz)
    OUT/per_query/                  groups_<role>.jsonl.gz, hits_s<seed>.jsonl.gz: the source of every number
    OUT/study.json                  what the analysis needs besides the per-query files (hashes, counts, runs)
    OUT/grids.json, OUT/plots/qualitative.png, OUT/plots/failures.png
                                    the retrieval grids (drawn from the datasets by the ``grids`` stage)
    OUT/results.json                every number with its interval (:mod:`covpr.study.analysis`)
    OUT/report.md, OUT/plots/*.png  the report (:mod:`covpr.study.report`)
    OUT/runs/study_<i>.json         in a merged folder: the study.json of each merged run
    OUT/runs/index.json             in a merged folder: the sha256 of each runs/study_<i>.json
"""

BENCH_JSON = "bench.json"
STUDY_JSON = "study.json"
RESULTS_JSON = "results.json"
GRIDS_JSON = "grids.json"
GATES_JSON = "gates.json"
"""In ``OUT/runs/<run>/``: the gated methods' parameters of that model (:class:`covpr.evaluation.gates.GateCalibration`)."""
REPORT_MD = "report.md"
STAGES_DIR = "stages"
PLOTS_DIR = "plots"
PER_QUERY_DIR = "per_query"
RUNS_DIR = "runs"
RUNS_INDEX = "index.json"
"""In a merged folder's ``runs/``: ``{"studies": {"study_<i>.json": sha256}}``, written by the merge and
checked by ``bench rebuild``."""
EVALS_DIR = "evals"
RANKED_NPZ = "ranked.npz"
EXTRA_HITS = "extra_hits.jsonl.gz"
CURVE_HITS = "curve_hits.jsonl.gz"
"""In ``OUT/evals/<run>/<role>/``: hits of every epoch checkpoint of a single-agent run (trained label
``none@e<epoch>``), the quality curve."""
CURVE_TRAINED = "none@e"
"""The trained label of an epoch checkpoint in the quality curve is ``none@e<epoch>``. Runs stop on their own
plateau, so seeds reach different epochs: a merged study keeps the epochs every seed has."""
CURVE_ROLES = ("gibson_like", "sweep")
"""The default datasets of the quality curve (``bench.curve_roles``)."""
CURVE_METHODS = ("single", "avg", "reorder", "srf", "srf-cluster")
GROUPS_FILE = "groups_{role}.jsonl.gz"
HITS_FILE = "hits_s{seed}.jsonl.gz"
VALUES_FILE = "values_s{seed}.jsonl.gz"
"""Per-query numbers of one seed beside its hits (dataset, trained, group, name, value), e.g. the
similarity ``c1`` of the ego's and the first collaborator's descriptors."""
VALUES = "values.jsonl.gz"
"""In ``OUT/evals/<run>/<role>/``: the evaluation's per-query values (gathered into VALUES_FILE)."""
WHY_ROLES = ("gibson_like", "sweep", "control")
"""Where the single-agent model's evaluation also records collaborator-only hits and ``c1`` (the control:
for its table's "collaborator alone" row, :data:`covpr.study.analysis.QUERY_TIME`)."""
GRID_PLOTS = ("qualitative", "failures")
FORMAT = "covpr-bench"
VERSION = 2
