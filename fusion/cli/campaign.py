"""``fusion campaign`` (Monte Carlo over seeded simulations, with the CRLB) and ``fusion batch`` (``fusion
run`` over many logs), both on Dask (``fusion.campaign``)."""
from __future__ import annotations

import json
from pathlib import Path

from fusion.cli.common import Progress, table
from fusion.units import fmt3


def _print_aggregate(agg: dict) -> None:
    rows = [("runs", f"{agg['ok']} ok of {agg['runs']}" + (f"; failed: {', '.join(f['run_id'] for f in agg['failed'])}"
                                                           if agg["failed"] else ""))]
    if "crlb" in agg:
        c = agg["crlb"]
        rows.append(("CRLB attitude RMS", f"{c['att_bound_rms_deg']:.4f} deg smoothed, {c['filtered_att_bound_rms_deg']:.4f} "
                                          f"deg filtered (per-sample posterior bound at truth)"))
        rows.append(("CRLB final bias", fmt3(c["bias_bound_final_deg_h"], "{:.2f}") + " deg/h"))
    g = agg.get("graph_at_truth")
    if g:
        rows.append(("graph at truth", f"{g['att_bound_rms_deg']:.4f} deg, final bias "
                                       + fmt3(g["bias_bound_final_deg_h"], "{:.2f}") + " deg/h (consistency reference)"))
    for name, d in agg.get("estimators", {}).items():
        ratios = (f"{d['attitude_to_bound']:.2f} x bound ({d['attitude_to_filtered_bound']:.2f} x filter bound), "
                  if "attitude_to_bound" in d else "")
        rows.append((f"{name} attitude RMS", f"{d['attitude_rms_deg']:.4f} deg (95 % CI {d['attitude_rms_ci95_deg'][0]:.4f}"
                                             f"-{d['attitude_rms_ci95_deg'][1]:.4f}), {ratios}"
                                             f"{d['attitude_consistency_ratio']:.2f} consistency"))
        if "bias_rms_final_deg_h" in d:
            rows.append((f"{name} bias RMS", fmt3(d["bias_rms_final_deg_h"], "{:.2f}") + " deg/h, "
                         + (fmt3(d["bias_to_bound"], "{:.2f}") + " x bound, " if "bias_to_bound" in d else "")
                         + fmt3(d["bias_consistency_ratio"], "{:.2f}") + " consistency"))
        rows.append((f"{name} NEES mean", f"{d['nees_mean']:.2f} over {d['nees_samples']} samples, 95 % band "
                     f"[{d['nees_band95'][0]:.2f}, {d['nees_band95'][1]:.2f}] "
                     f"({'inside' if d['nees_inside_band'] else 'OUTSIDE'})"))
    print(table("campaign aggregate", rows))


def cmd_campaign(args) -> int:
    from fusion.atomic import atomic_write_text
    from fusion.campaign import aggregate, campaign, plot_campaign, write_table
    from fusion.estimators import get_estimator
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ests = tuple(x.strip() for x in args.estimators.split(","))
    for e in ests:
        get_estimator(e)          # unknown names fail before any work starts
    with Progress("runs") as prog:
        rows = campaign(args.scenario, args.runs, out, duration_s=args.duration, estimators=ests,
                        first_seed=args.first_seed, scheduler=args.scheduler, workers=args.workers, progress=prog)
    agg = aggregate(rows)
    tab = write_table(rows, out / "runs_table")
    plot = plot_campaign(rows, agg, out / "campaign.png")
    atomic_write_text(out / "aggregate.json", json.dumps(agg, indent=2) + "\n")
    _print_aggregate(agg)
    print(f"table: {tab}" + (f"; plot: {plot}" if plot else "") + f"; aggregate: {out / 'aggregate.json'}")
    return 0


def cmd_batch(args) -> int:
    from fusion.campaign import fleet, write_table
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with Progress("logs") as prog:
        rows = fleet(args.logs, out, estimator=args.estimator, scheduler=args.scheduler, workers=args.workers,
                     progress=prog)
    tab = write_table(rows, out / "batch_table")
    lines = []
    for r in rows:
        if r.get("status") == "ok":
            s = r["summary"]
            acc = s.get("accuracy")
            lines.append((r["run_id"], f"ok  bias {fmt3(s['gyro_bias_final_deg_h'], '{:+.1f}')} deg/h, weakest sigma "
                          f"{s['observability']['attitude_sigma_principal_deg'][-1]:.3f} deg"
                          + (f", attitude RMS {acc['attitude_rms_deg']:.3f} deg" if acc else "")))
        else:
            lines.append((r["run_id"], f"FAILED  {r.get('error')}"))
    print(table(f"fusion batch: {sum(r.get('status') == 'ok' for r in rows)} of {len(rows)} logs ok", lines))
    print(f"table: {tab}")
    return 0


def add_parsers(sub) -> None:
    s = sub.add_parser("campaign", help="Monte Carlo: N seeded simulations estimated and scored on Dask, with the CRLB")
    s.add_argument("--scenario", default="orbit")
    s.add_argument("--runs", type=int, required=True)
    s.add_argument("--duration", type=float, default=None, help="seconds per run (default per scenario)")
    s.add_argument("--estimators", default="isam2,mekf")
    s.add_argument("--first-seed", type=int, default=1)
    s.add_argument("--scheduler", default=None, help="an existing Dask scheduler, e.g. tcp://host:8786")
    s.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes (default 2)")
    s.add_argument("--out", default="campaign_out")
    s.set_defaults(func=cmd_campaign)

    s = sub.add_parser("batch", help="fusion run over many logs on Dask, one summary table")
    s.add_argument("logs", help="a folder of .mcap logs or a glob")
    s.add_argument("--estimator", default="isam2")
    s.add_argument("--scheduler", default=None)
    s.add_argument("--workers", type=int, default=2)
    s.add_argument("--out", default="batch_out")
    s.set_defaults(func=cmd_batch)
