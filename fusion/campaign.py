"""Accuracy campaigns and fleet processing on Dask (dask.distributed; no home-made process pool).

``campaign``: N seeded simulations, each estimated and scored against two references of the same run:
the posterior Cramer-Rao bound of the per-sample problem (fusion.bounds: every gyro and magnetometer
sample, linearised at truth, no keyframes: the bound) and the estimator's own keyframed graph
evaluated at truth (its marginals: a consistency reference, since it shares the graph's approximations).
``fleet``: ``fusion run`` over many logs. Both run on a ``LocalCluster`` of K worker processes by default, or on an existing cluster given its scheduler address; a failing run is recorded
with its error and the others go on; each finished run is stored as one JSON file in ``OUT/runs/`` so a
rerun skips it (resumable).

Aggregates (``aggregate``): per estimator the RMS attitude and bias errors with 95 % confidence intervals
(chi-square on the pooled squared errors), the NEES mean against its chi-square 95 % band, the bound
(``crlb``) and the graph at truth (``graph_at_truth``), and per estimator ``attitude_to_bound`` /
``bias_to_bound`` (achieved RMS over the per-sample CRLB of a smoother; ``attitude_to_filtered_bound``
over that of a causal filter) and ``attitude_consistency_ratio`` / ``bias_consistency_ratio`` (over the
graph at truth).
"""
from __future__ import annotations

import glob
import json
import math
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fusion.errors import ConfigError, FusionError
from fusion.estimators.setup import RunOptions

NEES_EPOCHS_FRACTIONS = (0.3, 0.5, 0.7, 0.9)   # epochs scored per run: > 1000 s apart on an orbit


@dataclass(frozen=True)
class RunSpec:
    scenario: str
    seed: int
    duration_s: float | None
    estimators: tuple[str, ...]

    @property
    def run_id(self) -> str:
        return f"{self.scenario}_seed{self.seed:05d}"


# ----------------------------------------------------------------------------- one run (on a worker)

def graph_marginals_at_truth(meas, config) -> dict:
    """Marginals of the estimator's own keyframed graph linearised at truth, per keyframe: the CONSISTENCY
    reference (it shares the graph's approximations; the bound is fusion.bounds). Keys: ``kf_t_ns``
    (K,), ``cov_att_ref_rad2`` (K, 3, 3) about the reference axes, ``cov_bias_rad2_s2`` (K, 3, 3) and
    ``prior_cov_ref_rad2`` (the alignment's attitude prior the graph was given)."""
    import gtsam
    from factors import B, R
    from fusion.estimators.alignment import align
    from fusion.estimators.graph import GraphBuilder, cov_body_to_ref, initial_values, prior_graph
    from fusion.estimators.problem import build_problem
    from fusion.estimators.big_stack import run_with_big_stack
    from fusion.metrics import truth_attitude_at, truth_bias_at
    prob = build_problem(meas, config)
    builder = GraphBuilder(prob, config)
    al = align(prob, meas, config)
    graph = prior_graph(prob, builder, al)
    for k in range(prob.n_keyframes - 1):
        g, _ = builder.interval(k, np.zeros(3))
        graph.push_back(g)
    # the keyframe stamps are gyro stamps moved back by the low-pass delay: truth at those instants
    R_true, _ = truth_attitude_at(meas.truth, prob.kf_t_ns)
    b_true = truth_bias_at(meas.truth, prob.kf_t_ns)
    if b_true is None:
        b_true = np.zeros((prob.n_keyframes, 3))
    values = initial_values(al, config)
    Rm = R_true.as_matrix()
    for k in range(prob.n_keyframes):
        if k == 0:
            values.update(R(0), gtsam.Rot3(Rm[0]))
            values.update(B(0), b_true[0])
        else:
            values.insert(R(k), gtsam.Rot3(Rm[k]))
            values.insert(B(k), b_true[k])
        for key, v in builder.new_values(k):          # velocity on the ground: zero (not in the truth)
            values.insert(key, v)

    def solve():
        marg = gtsam.Marginals(graph, values)
        att = np.array([cov_body_to_ref(Rm[k], np.asarray(marg.marginalCovariance(R(k))))
                        for k in range(prob.n_keyframes)])
        bias = np.array([np.asarray(marg.marginalCovariance(B(k))) for k in range(prob.n_keyframes)])
        return att, bias

    att, bias = run_with_big_stack(solve)
    return {"kf_t_ns": prob.kf_t_ns.copy(), "cov_att_ref_rad2": att, "cov_bias_rad2_s2": bias,
            "prior_cov_ref_rad2": np.asarray(al.cov_ref_rad2, float)}


def _settled(t_ns: np.ndarray) -> np.ndarray:
    from fusion.metrics import SETTLE_FRACTION
    t_s = (t_ns - t_ns[0]) * 1e-9
    return t_s >= SETTLE_FRACTION * t_s[-1]


def _bound_summary(t_ns, cov_att, cov_bias) -> dict:
    """RMS of the attitude bound over the scored (settled) epochs, deg; final bias bound per axis, deg/h."""
    ok = _settled(t_ns)
    tr = np.einsum("nii->n", cov_att[ok])
    return {"att_bound_rms_deg": float(math.degrees(math.sqrt(np.mean(tr)))),
            "bias_bound_final_deg_h": [float(math.sqrt(v) * 180 / math.pi * 3600) for v in np.diag(cov_bias[-1])]}


def crlb_at_truth(meas, config) -> dict:
    """Both references of a run at the keyframe epochs the estimates are scored at:
    ``graph`` (the keyframed graph's marginals at truth: a consistency reference) and ``per_sample``
    (fusion.bounds: the posterior CRLB of every gyro and magnetometer sample, smoothed, and
    ``filtered_att_bound_rms_deg`` its causal-filter counterpart), given the same attitude prior."""
    from fusion.bounds import bound_at_truth
    g = graph_marginals_at_truth(meas, config)
    t0 = time.perf_counter()
    pb = bound_at_truth(meas, config, g["kf_t_ns"], P0_att_ref_rad2=g["prior_cov_ref_rad2"])
    ps = _bound_summary(pb.t_ns, pb.cov_att_ref_rad2, pb.cov_bias_rad2_s2)
    ps["filtered_att_bound_rms_deg"] = _bound_summary(pb.t_ns, pb.filtered_cov_att_ref_rad2,
                                                      pb.filtered_cov_bias_rad2_s2)["att_bound_rms_deg"]
    ps.update(mag_samples=pb.mag_samples, gyro_intervals=pb.gyro_intervals, wall_s=time.perf_counter() - t0)
    return {"graph": _bound_summary(g["kf_t_ns"], g["cov_att_ref_rad2"], g["cov_bias_rad2_s2"]), "per_sample": ps}


def run_one(spec: RunSpec, options: RunOptions = RunOptions()) -> dict:
    """Simulate, estimate with every requested estimator, score; never raises (errors are rows)."""
    t0 = time.perf_counter()
    row = {"run_id": spec.run_id, **{k: v for k, v in asdict(spec).items() if k != "estimators"}}
    try:
        from fusion.estimators import get_estimator
        from fusion.estimators.setup import resolve
        from fusion.metrics import accuracy, attitude_error_ref_rad, nees
        from fusion.simulate.scenarios import simulate
        meas = simulate(spec.scenario, duration_s=spec.duration_s, seed=spec.seed)
        cfg = resolve(meas, options).config        # the configuration `fusion run` gives the simulated log
        row["crlb"] = crlb_at_truth(meas, cfg)
        row["results"] = {}
        for name in spec.estimators:
            t = time.perf_counter()
            est = get_estimator(name)(meas, cfg)
            acc = accuracy(est, meas)
            err, _ = attitude_error_ref_rad(est, meas.truth)
            t_s = (est.t_ns - est.t_ns[0]) * 1e-9
            idx = [int(np.argmin(np.abs(t_s - f * t_s[-1]))) for f in NEES_EPOCHS_FRACTIONS]
            row["results"][name] = {
                "attitude_rms_deg": acc["attitude_rms_deg"], "attitude_max_deg": acc["attitude_max_deg"],
                "nees_mean_run": acc["nees_mean"],
                "nees_samples": [float(x) for x in nees(err[idx], est.cov_att_rad2[idx])],
                "bias_error_final_deg_h": acc.get("bias_error_final_deg_h"),
                "bias_sigma_final_deg_h": acc.get("bias_sigma_final_deg_h"),
                "wall_s": time.perf_counter() - t,
            }
        row["status"] = "ok"
    except FusionError as exc:
        row.update(status="failed", error=str(exc))
    except Exception as exc:  # a worker must report, not die: the row carries the error
        row.update(status="failed", error=f"{type(exc).__name__}: {exc}",
                   traceback=traceback.format_exc(limit=5))
    row["wall_s"] = time.perf_counter() - t0
    return row


def run_log(path: str, estimator: str, out_dir: str, options: RunOptions = RunOptions()) -> dict:
    """``fusion run`` on one log of a fleet (``options``: its RunOptions); never raises."""
    t0 = time.perf_counter()
    row = {"run_id": Path(path).stem, "log": str(path), "estimator": estimator}
    try:
        from fusion import api          # the same calls as `fusion run` (its defaults, its setup)
        meas = api.read_log(path)
        run = api.estimate(meas, estimator, options, check=False)
        out = Path(out_dir) / "fused" / (Path(path).stem + ".fused.mcap")
        out.parent.mkdir(parents=True, exist_ok=True)
        api.write_fused(out, run, copy_from=path)
        row.update(status="ok", output=str(out), summary=run.summary)
    except FusionError as exc:
        row.update(status="failed", error=str(exc))
    except Exception as exc:
        row.update(status="failed", error=f"{type(exc).__name__}: {exc}")
    row["wall_s"] = time.perf_counter() - t0
    return row


# ----------------------------------------------------------------------------- the cluster

def _client(scheduler: str | None, workers: int):
    from dask.distributed import Client, LocalCluster
    if scheduler:
        return Client(scheduler), None
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=40)
    return Client(cluster), cluster


def _store(path: Path, row: dict) -> None:
    from fusion.atomic import atomic_write_text
    atomic_write_text(path, json.dumps(row, indent=1, default=float), "campaign row")


def execute(tasks: list[tuple[str, object, tuple]], out_dir: Path, *, scheduler=None, workers=2,
            progress=None) -> list[dict]:
    """Run ``fn(*args)`` for each (run_id, fn, args) not already stored in out_dir/runs; returns all rows."""
    runs_dir = Path(out_dir) / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    rows, todo = {}, []
    for run_id, fn, args in tasks:
        p = runs_dir / f"{run_id}.json"
        if p.exists():
            try:
                row = json.loads(p.read_text())
                if row.get("status") == "ok":
                    rows[run_id] = row
                    continue
            except json.JSONDecodeError:
                pass
        todo.append((run_id, fn, args))
    done = len(rows)
    if progress:
        progress(done, len(tasks))
    if todo:
        from dask.distributed import as_completed
        client, cluster = _client(scheduler, workers)
        try:
            futs = {client.submit(fn, *args, key=f"{run_id}-{time.time_ns()}", pure=False): run_id
                    for run_id, fn, args in todo}
            for fut in as_completed(futs):
                run_id = futs[fut]
                try:
                    row = fut.result()
                except Exception as exc:      # the worker process itself died
                    row = {"run_id": run_id, "status": "failed", "error": f"worker lost: {exc}"}
                _store(runs_dir / f"{run_id}.json", row)
                rows[run_id] = row
                done += 1
                if progress:
                    progress(done, len(tasks))
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    return [rows[r] for r, _, _ in tasks]


def campaign(scenario: str, runs: int, out_dir, *, duration_s=None, estimators=("isam2", "mekf"),
             first_seed: int = 1, scheduler=None, workers=2, progress=None,
             options: RunOptions = RunOptions()) -> list[dict]:
    if runs < 1:
        raise ConfigError(f"--runs: expected >= 1, got {runs}")
    specs = [RunSpec(scenario, first_seed + i, duration_s, tuple(estimators)) for i in range(runs)]
    return execute([(s.run_id, run_one, (s, options)) for s in specs], Path(out_dir), scheduler=scheduler,
                   workers=workers, progress=progress)


def fleet(pattern: str, out_dir, *, estimator="isam2", scheduler=None, workers=2, progress=None,
          options: RunOptions = RunOptions()) -> list[dict]:
    p = Path(pattern)
    paths = sorted(str(x) for x in p.glob("*.mcap")) if p.is_dir() else sorted(glob.glob(pattern))
    paths = [x for x in paths if not x.endswith(".fused.mcap")]
    if not paths:
        raise ConfigError(f"{pattern}: expected a folder or glob with .mcap logs, got none")
    (Path(out_dir) / "fused").mkdir(parents=True, exist_ok=True)
    return execute([(Path(x).stem, run_log, (x, estimator, str(out_dir), options)) for x in paths], Path(out_dir),
                   scheduler=scheduler, workers=workers, progress=progress)


# ----------------------------------------------------------------------------- aggregation

def _rms_ci(sq: np.ndarray, dof_per: int = 1) -> tuple[float, float, float]:
    """RMS of squared errors with a chi-square 95 % interval (errors treated as independent)."""
    from scipy.stats import chi2
    n = len(sq) * dof_per
    ms = float(np.mean(sq))
    lo = math.sqrt(ms * n / chi2.ppf(0.975, n))
    hi = math.sqrt(ms * n / chi2.ppf(0.025, n))
    return math.sqrt(ms), lo, hi


def aggregate(rows: list[dict]) -> dict:
    from fusion.metrics import chi2_band_of_mean
    ok = [r for r in rows if r.get("status") == "ok"]
    out = {"runs": len(rows), "ok": len(ok), "failed": [
        {"run_id": r["run_id"], "error": r.get("error")} for r in rows if r.get("status") != "ok"]}
    if not ok:
        return out
    # per run: "graph" = the keyframed graph's marginals at truth (consistency), "per_sample" = the
    # posterior CRLB of every sample (fusion.bounds: the bound); rows stored before the per-sample bound
    # existed hold the graph's numbers alone
    graph_b = [r["crlb"].get("graph", r["crlb"]) for r in ok]
    has_ps = all("per_sample" in r["crlb"] for r in ok)

    def pooled(bounds, key):
        a = np.array([b[key] for b in bounds], float)
        return np.sqrt(np.mean(a**2, axis=0))

    out["graph_at_truth"] = {"att_bound_rms_deg": float(pooled(graph_b, "att_bound_rms_deg")),
                             "bias_bound_final_deg_h": pooled(graph_b, "bias_bound_final_deg_h").tolist()}
    if has_ps:
        ps_b = [r["crlb"]["per_sample"] for r in ok]
        out["crlb"] = {"att_bound_rms_deg": float(pooled(ps_b, "att_bound_rms_deg")),
                       "filtered_att_bound_rms_deg": float(pooled(ps_b, "filtered_att_bound_rms_deg")),
                       "bias_bound_final_deg_h": pooled(ps_b, "bias_bound_final_deg_h").tolist()}
    per = {}
    for name in ok[0]["results"]:
        res = [r["results"][name] for r in ok if name in r.get("results", {})]
        att = np.array([x["attitude_rms_deg"] for x in res])
        a_rms, a_lo, a_hi = _rms_ci(att**2)
        d = {"attitude_rms_deg": a_rms, "attitude_rms_ci95_deg": [a_lo, a_hi],
             "attitude_consistency_ratio": a_rms / out["graph_at_truth"]["att_bound_rms_deg"]}
        if has_ps:
            d["attitude_to_bound"] = a_rms / out["crlb"]["att_bound_rms_deg"]
            d["attitude_to_filtered_bound"] = a_rms / out["crlb"]["filtered_att_bound_rms_deg"]
        be = np.array([x["bias_error_final_deg_h"] for x in res if x["bias_error_final_deg_h"] is not None])
        if len(be):
            b_rms = np.sqrt(np.mean(be**2, axis=0))
            d["bias_rms_final_deg_h"] = [float(x) for x in b_rms]
            d["bias_rms_ci95_deg_h"] = [list(_rms_ci(be[:, i] ** 2)[1:]) for i in range(3)]
            d["bias_consistency_ratio"] = (b_rms / np.asarray(out["graph_at_truth"]["bias_bound_final_deg_h"])).tolist()
            if has_ps:
                d["bias_to_bound"] = [float(x) for x in b_rms / np.asarray(out["crlb"]["bias_bound_final_deg_h"])]
        nees_s = np.concatenate([x["nees_samples"] for x in res])
        lo, hi = chi2_band_of_mean(3, len(nees_s), 0.95)
        d.update({"nees_mean": float(nees_s.mean()), "nees_band95": [lo, hi],
                  "nees_inside_band": bool(lo < nees_s.mean() < hi), "nees_samples": int(len(nees_s))})
        per[name] = d
    out["estimators"] = per
    return out


def write_table(rows: list[dict], path_stem: Path) -> Path:
    """One row per run (per estimator): Parquet when pyarrow is installed, else CSV."""
    flat = []
    for r in rows:
        base = {"run_id": r["run_id"], "status": r.get("status"), "error": r.get("error", ""),
                "wall_s": r.get("wall_s")}
        for k in ("scenario", "seed", "duration_s", "log"):
            if k in r:
                base[k] = r[k]
        if "crlb" in r:
            base["att_graph_at_truth_rms_deg"] = r["crlb"].get("graph", r["crlb"])["att_bound_rms_deg"]
            if "per_sample" in r["crlb"]:
                base["att_bound_rms_deg"] = r["crlb"]["per_sample"]["att_bound_rms_deg"]
        results = r.get("results") or {}
        if not results:
            flat.append(base)
        for name, x in results.items():
            row = dict(base, estimator=name, attitude_rms_deg=x["attitude_rms_deg"],
                       attitude_max_deg=x["attitude_max_deg"], nees_mean_run=x["nees_mean_run"])
            for i, ax in enumerate("xyz"):
                if x.get("bias_error_final_deg_h"):
                    row[f"bias_err_{ax}_deg_h"] = x["bias_error_final_deg_h"][i]
                    row[f"bias_sigma_{ax}_deg_h"] = x["bias_sigma_final_deg_h"][i]
            flat.append(row)
        if "summary" in r:
            s = r["summary"]
            acc = s.get("accuracy") or {}
            flat[-1].update({
                "estimator": r.get("estimator"), "epochs": s["epochs"], "duration_s": s["duration_s"],
                "attitude_rms_deg": acc.get("attitude_rms_deg"), "weakest_sigma_deg":
                s["observability"]["attitude_sigma_principal_deg"][-1],
                "bias_x_deg_h": s["gyro_bias_final_deg_h"][0], "bias_y_deg_h": s["gyro_bias_final_deg_h"][1],
                "bias_z_deg_h": s["gyro_bias_final_deg_h"][2], "output": r.get("output")})
    keys = sorted({k for row in flat for k in row})
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
        table = pa.Table.from_pylist([{k: row.get(k) for k in keys} for row in flat])
        path = path_stem.with_suffix(".parquet")
        pq.write_table(table, path)
        return path
    except ImportError:
        import csv
        path = path_stem.with_suffix(".csv")
        with path.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            for row in flat:
                w.writerow(row)
        return path


def plot_campaign(rows: list[dict], agg: dict, path: Path) -> Path | None:
    ok = [r for r in rows if r.get("status") == "ok"]
    if not ok:
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
    bound = np.array([r["crlb"]["per_sample"]["att_bound_rms_deg"] if "per_sample" in r["crlb"]
                      else r["crlb"]["att_bound_rms_deg"] for r in ok])
    for name in ok[0]["results"]:
        att = np.array([r["results"][name]["attitude_rms_deg"] for r in ok])
        a1.scatter(bound, att, s=12, label=name)
        nees_s = np.concatenate([r["results"][name]["nees_samples"] for r in ok])
        a2.hist(nees_s, bins=30, alpha=0.5, density=True, label=f"{name} (mean {nees_s.mean():.2f})")
    lim = [0, max(a1.get_xlim()[1], a1.get_ylim()[1])]
    a1.plot(lim, lim, "k--", lw=0.8, label="achieved = bound")
    a1.set_xlabel("per-sample posterior CRLB at truth, attitude RMS [deg]")
    a1.set_ylabel("achieved attitude RMS [deg]")
    a1.set_title("Achieved accuracy against the Cramer-Rao bound")
    a1.legend(fontsize=8)
    from scipy.stats import chi2
    x = np.linspace(0, 15, 200)
    a2.plot(x, chi2.pdf(x, 3), "k", lw=1, label="chi-square, 3 dof")
    a2.set_xlabel("NEES (3-dof attitude)")
    a2.set_ylabel("density [1]")
    a2.set_title("NEES over runs")
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
