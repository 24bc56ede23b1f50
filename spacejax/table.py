"""The per-scenario table of a sweep as Parquet (``scenarios.parquet``), and back.

The file holds, per scenario, every input the rollout was given (the sampled values as
simulated: clipped residual gains, the plant's masses and inertias, the initial state
with its zero-momentum base rate, the reference, and lam_hat0 / v0 when sampled; the
rollout casts them to the sweep's dtype) and every metric (the float dtype of the
rollout, per joint ``name_1``, ``name_2``), i.e. the columns of
:meth:`spacejax.sweep.SweepResult.columns` in that order and with their dtypes. Each field
carries its unit (field metadata ``unit``), and the schema metadata key ``spacejax`` holds
JSON: ``format``, ``units``, ``sweep`` (the settings that determine every result bit:
N, seed, controller, gains, lam_bounds, horizon, step, dtype, CPU code generation,
distribution, the versions of spacejax and JAX) and ``shard`` (None, or ``{index, count,
start, stop}`` for a shard's part).

:func:`scenarios_from_columns` rebuilds the :class:`~spacejax.Scenarios` from the table
alone, and :func:`result_from_table` the :class:`~spacejax.sweep.SweepResult`: its
``columns()`` equal the file's, so the CSV written from it equals the sweep's byte for byte.
"""

from __future__ import annotations

import json
import os

import numpy as np

from .io import atomic_write, from_jsonable, to_jsonable, write_csv_columns

__all__ = ["FORMAT", "column_units", "write_table", "read_table", "scenarios_from_columns",
           "metrics_from_columns", "result_from_table", "write_failures", "TableError"]

FORMAT = "spacejax.scenarios/1"
META_KEY = b"spacejax"
ROW_GROUP = 1 << 16
COMPRESSION = "zstd"


class TableError(ValueError):
    """A scenarios table that cannot be used (names the file)."""


def column_units(names) -> dict:
    """Unit of each column name (``"-"`` for counts, codes, names and flags)."""
    from .drivers import INPUTS
    from .requirements import METRICS

    field_unit = {f: u for f, u, _ in METRICS.values()}
    fixed = {"index": "-", "n_fail": "-", "status": "-", "status_name": "-", "success": "-",
             "l0": "m", "l1": "m", "l2": "m", "a1": "m", "a2": "m"}
    out = {}
    for n in names:
        if n in fixed:
            out[n] = fixed[n]
        elif n in INPUTS:
            out[n] = INPUTS[n]
        elif n.startswith(("phase_", "offset_", "q0_")):
            out[n] = "rad"
        elif n.startswith("qd0_"):
            out[n] = "rad/s"
        elif n in field_unit:
            out[n] = field_unit[n]
        elif n.rsplit("_", 1)[0] in field_unit:  # name_1, name_2, name_max
            out[n] = field_unit[n.rsplit("_", 1)[0]]
        else:
            out[n] = "-"
    return out


def _arrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ModuleNotFoundError:  # pragma: no cover - a runtime dependency
        raise ValueError("scenarios.parquet needs pyarrow (pip install pyarrow)") from None
    return pa, pq


def write_table(path, cols: dict, sweep: dict, *, shard: dict | None = None) -> None:
    """``cols`` (SweepResult.columns()) as Parquet at ``path``, atomically, with units and
    ``sweep`` settings (JSON-able) in the schema metadata (see the module doc)."""
    pa, pq = _arrow()
    units = column_units(cols)
    fields, arrays = [], []
    for name, v in cols.items():
        a = np.asarray(v)
        arr = pa.array(a.tolist() if a.dtype.kind in "US" else a,
                       type=pa.string() if a.dtype.kind in "USO" else None)
        fields.append(pa.field(name, arr.type, metadata={"unit": units[name]}))
        arrays.append(arr)
    meta = {"format": FORMAT, "units": units, "sweep": to_jsonable(sweep),
            "shard": to_jsonable(shard)}
    schema = pa.schema(fields, metadata={META_KEY: json.dumps(meta, sort_keys=True)})
    table = pa.Table.from_arrays(arrays, schema=schema)
    atomic_write(path, lambda tmp: pq.write_table(table, tmp, compression=COMPRESSION,
                                                   row_group_size=ROW_GROUP),
                 suffix=".parquet")


def read_table(path) -> tuple[dict, dict]:
    """``(columns, meta)`` of a scenarios.parquet: numpy columns in file order and the
    ``spacejax`` metadata; TableError naming the file if it is missing, not Parquet or not
    a spacejax table."""
    pa, pq = _arrow()
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise TableError(f"{path} is missing")
    try:
        t = pq.read_table(path)
    except Exception as e:  # noqa: BLE001 - pyarrow raises several types for bad files
        raise TableError(f"{path} is not a readable Parquet file "
                         f"({type(e).__name__}: {' '.join(str(e).split())[:120]})") from None
    raw = (t.schema.metadata or {}).get(META_KEY)
    try:
        meta = from_jsonable(json.loads(raw))
        assert meta["format"] == FORMAT
    except Exception:  # noqa: BLE001
        raise TableError(f"{path} is Parquet but not a spacejax scenarios table (no "
                         f"{META_KEY.decode()} metadata of format {FORMAT})") from None
    cols = {}
    for name in t.column_names:
        c = t.column(name)
        if pa.types.is_string(c.type) or pa.types.is_large_string(c.type):
            cols[name] = np.array(c.to_pylist())
        else:
            cols[name] = c.to_numpy()
    return cols, meta


def scenarios_from_columns(cols: dict):
    """The :class:`~spacejax.Scenarios` the table's input columns describe (the values the
    sweep simulated, in the sampled float64)."""
    from .faults import FaultScenario
    from .params import RobotParams
    from .reference import SineReference
    from .rollout import PlantState
    from .scenarios import _ROBOT_FIELDS, Scenarios

    pair = lambda n: np.stack([np.asarray(cols[f"{n}_1"]), np.asarray(cols[f"{n}_2"])], axis=1)
    try:
        robot = RobotParams(**{k: np.asarray(cols[k]) for k in _ROBOT_FIELDS})
        fault = FaultScenario(t_fault=pair("t_fault"), lam=pair("lam"), ramp=pair("ramp"))
        ref = SineReference(amplitude=pair("amplitude"), omega=pair("omega"),
                            phase=pair("phase"), offset=pair("offset"))
        x0 = PlantState(q=np.stack([cols[f"q0_{j}"] for j in range(3)], axis=1),
                        qd=np.stack([cols[f"qd0_{j}"] for j in range(3)], axis=1))
    except KeyError as e:
        raise TableError(f"the table has no column {e.args[0]}: not a sweep's scenarios "
                         f"table") from None
    opt = {n: (pair(n) if f"{n}_1" in cols else None) for n in ("lam_hat0", "v0")}
    return Scenarios(robot=robot, fault=fault, reference=ref, x0=x0,
                     index=np.asarray(cols["index"]), **opt)


def metrics_from_columns(cols: dict):
    """The :class:`~spacejax.Metrics` of the table's metric columns (their dtypes)."""
    from .metrics import Metrics
    from .requirements import PER_JOINT

    return Metrics(**{f: (np.stack([cols[f"{f}_1"], cols[f"{f}_2"]], axis=1)
                          if f in PER_JOINT else np.asarray(cols[f]))
                      for f in Metrics._fields})


def result_from_table(cols: dict, meta: dict):
    """A :class:`~spacejax.sweep.SweepResult` of a table (no timing): ``columns()`` equal
    ``cols``."""
    from .sweep import SweepResult

    s = meta.get("sweep", {})
    config = {k: s[k] for k in ("controller", "t_final", "dt", "dtype", "window", "lam_band",
                                "bounds", "success_tol") if k in s}
    return SweepResult(scenarios=scenarios_from_columns(cols), metrics=metrics_from_columns(cols),
                       timing={}, config=config)


def write_failures(path, cols: dict, failed_by: dict, inputs) -> int:
    """``failures.csv``: one row per scenario failing any requirement: its index, the
    dispersed ``inputs`` and the requirements it fails (``;``-separated); returns the rows."""
    names = list(failed_by)
    bad = np.zeros(len(cols["index"]), bool)
    for k in names:
        bad |= np.asarray(failed_by[k], bool)
    rows = np.flatnonzero(bad)
    which = [";".join(k for k in names if failed_by[k][i]) for i in rows]
    out = {"index": np.asarray(cols["index"])[rows],
           **{n: np.asarray(cols[n])[rows] for n in inputs},
           "status_name": np.asarray(cols["status_name"])[rows],
           "failed": np.array(which, dtype=object)}
    write_csv_columns(path, out)
    return int(rows.size)
