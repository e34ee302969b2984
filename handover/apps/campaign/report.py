"""A campaign's table (campaign.csv, written and read here) and its report.html.

    python -m handover.apps.campaign.report DIR   # rewrites DIR/report.html from DIR/campaign.csv

The report, with PNG plots: per arm (family/variant), the handover success
rate with its Wilson score interval, guard-distance violations, the
distributions of the smallest distance, time to handover, torque at transfer,
FoV fraction, NMPC time and real-time factor; ablations side by side on the
same seeds; the worst episodes with the command that replays each; and the
targets of issue 9 (>= 95 % success on the default randomization, 0 guard
violations, both cores used), computed and printed.
"""

import csv
import html
import json
import math
import sys
from pathlib import Path

import numpy as np

from handover.utils import atomic_write_text, atomic_writer

TABLE_FILE = "campaign.csv"
# What the campaign's invocations recorded (the base, the ranges, each
# invocation's workers and times).
INFO_FILE = "campaign.json"
REPORT_FILE = "report.html"

SUCCESS_TARGET = 0.95
# "Uses both cores": the episodes' CPU time over the campaign's wall time, as a
# fraction of the cores it could use (min(workers, CPUs)).
CPU_USE_TARGET = 0.8

# metric column -> (plot title, unit)
DISTRIBUTIONS = {
    "min_planar_distance_m": ("smallest planar distance d_hr", "m"),
    "handover_time_s": ("time to handover", "s"),
    "sum_abs_tau_at_transfer_Nm": ("sum |tau_h| at transfer", "N m"),
    "constrained_best_sum_abs_tau_Nm": ("least sum |tau_h| the constraints allow", "N m"),
    "tau_gap_to_constrained_Nm": ("sum |tau_h| at transfer - that least", "N m"),
    "fov_fraction": ("fraction of time in the FoV", ""),
    "unseen_fraction_near": ("fraction of REACH-TRANSFER unseen", ""),
    "approach_path_rmse_m": ("RMS error to the planned path in APPROACH", "m"),
    "max_tilt_deg": ("largest tilt of the robot", "deg"),
    "max_body_rate_rad_s": ("largest body rate of the robot", "rad/s"),
    "nmpc_ms_median": ("NMPC time per step (median)", "ms"),
    "nmpc_ms_p95": ("NMPC time per step (p95)", "ms"),
    "real_time_factor": ("real-time factor", ""),
}


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % for z = 1.96).

    (p̂ + z²/2n ± z sqrt(p̂(1−p̂)/n + z²/4n²)) / (1 + z²/n); (0, 1) for n = 0.
    """
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At k = 0 and k = n a bound is exactly 0 or 1 (the square root is z/2n).
    lo = 0.0 if successes == 0 else max(0.0, center - half)
    hi = 1.0 if successes == n else min(1.0, center + half)
    return lo, hi


def _parse(value: str):
    if value == "":
        return None
    if value in ("True", "False"):
        return value == "True"
    try:
        f = float(value)
    except ValueError:
        return value
    return int(f) if f.is_integer() and "." not in value and "e" not in value.lower() else f


def write_table(rows: list[dict], path: Path) -> None:
    """campaign.csv: the union of the rows' columns, in first-seen order; None is
    an empty cell (`load_table` reads it back as None)."""
    columns = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    with atomic_writer(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, restval="")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})


def load_table(path: str | Path) -> list[dict]:
    """campaign.csv as typed rows (numbers, booleans, None for empty cells)."""
    with open(path, newline="") as f:
        return [{k: _parse(v) for k, v in row.items()} for row in csv.DictReader(f)]


def load_info(out_dir: str | Path) -> dict:
    """campaign.json's content, {} when there is none."""
    f = Path(out_dir) / INFO_FILE
    return json.loads(f.read_text()) if f.is_file() else {}


def _arm(row) -> str:
    return f"{row['family']}/{row['variant']}"


def _values(rows, key) -> np.ndarray:
    v = [r.get(key) for r in rows]
    return np.array([x for x in v if isinstance(x, (int, float)) and not isinstance(x, bool)
                     and math.isfinite(x)], dtype=float)


def summarize_arm(rows: list[dict]) -> dict:
    """Counts, the success rate with its Wilson interval, guard violations,
    how failed handovers ended, and each distribution's median and p95."""
    n = len(rows)
    ran = [r for r in rows if r.get("status") == "ok"]
    successes = sum(1 for r in ran if r.get("success") is True)
    lo, hi = wilson_interval(successes, n)
    unsafe = [r for r in ran if r.get("success") is not True and not _ended_safe(r)]
    out = {
        "episodes": n, "completed": len(ran),
        "failed": sum(1 for r in rows if r.get("status") == "failed"),
        "crashed": sum(1 for r in rows if r.get("status") == "crashed"),
        "not_run": sum(1 for r in rows if r.get("status") not in ("ok", "failed", "crashed")),
        "successes": successes, "success_rate": successes / n if n else None,
        "success_ci95": [lo, hi],
        "guard_violation_samples": int(sum(r.get("guard_violations") or 0 for r in ran)),
        "episodes_with_guard_violation": sum(1 for r in ran
                                             if (r.get("guard_violations") or 0) > 0),
        "failed_handovers_not_ended_safe": len(unsafe),
        "episodes_below_floor": sum(1 for r in ran if _below_floor(r)),
    }
    for key in DISTRIBUTIONS:
        v = _values(ran, key)
        out[key] = ({"median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
                     "min": float(np.min(v)), "max": float(np.max(v)), "n": len(v)}
                    if len(v) else None)
    return out


ERROR_BY_DISTANCE = "human_error_by_distance"


def pooled_error_by_distance(rows: list[dict]) -> list[dict]:
    """Fig. 5 over a campaign's completed episodes: per bin of the camera's
    distance to the trunk, the samples and the RMS position and yaw error of
    the person's estimate, pooled exactly (each episode's bin weighs by its
    samples: Σ n rmse² / Σ n), and how many episodes reached the bin. Empty
    if the episodes lack the metric."""
    ran = [r for r in rows if r.get("status") == "ok"]
    out = []
    i = 0
    while ran and f"{ERROR_BY_DISTANCE}_count_{i}" in ran[0]:
        n_total, sse_p, sse_psi, episodes = 0, 0.0, 0.0, 0
        for r in ran:
            n = r.get(f"{ERROR_BY_DISTANCE}_count_{i}") or 0
            e_p = r.get(f"{ERROR_BY_DISTANCE}_position_rmse_m_{i}")
            e_psi = r.get(f"{ERROR_BY_DISTANCE}_yaw_rmse_deg_{i}")
            if n and isinstance(e_p, (int, float)) and isinstance(e_psi, (int, float)):
                n_total += n
                sse_p += n * e_p**2
                sse_psi += n * e_psi**2
                episodes += 1
        out.append({"from_m": ran[0].get(f"{ERROR_BY_DISTANCE}_edges_m_{i}"),
                    "to_m": ran[0].get(f"{ERROR_BY_DISTANCE}_edges_m_{i + 1}"),
                    "samples": n_total, "episodes": episodes,
                    "position_rmse_m": math.sqrt(sse_p / n_total) if n_total else None,
                    "yaw_rmse_deg": math.sqrt(sse_psi / n_total) if n_total else None})
        i += 1
    return out


def _plot_error_by_distance(bins: list[dict], path: Path) -> bool:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    bins = [b for b in bins if b["samples"]]
    if not bins:
        return False
    centre = [0.5 * (b["from_m"] + b["to_m"]) for b in bins]
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    ax.plot(centre, [100 * b["position_rmse_m"] for b in bins], "o-", label="position [cm]")
    ax.plot(centre, [b["yaw_rmse_deg"] for b in bins], "s--", label="yaw [deg]")
    for c, b in zip(centre, bins):
        ax.annotate(f"{b['samples']}", (c, 100 * b["position_rmse_m"]), fontsize=6,
                    textcoords="offset points", xytext=(0, 4), ha="center")
    ax.set_xlabel("camera's distance to the trunk [m] (samples per bin marked)")
    ax.set_ylabel("RMS error of the estimate")
    ax.set_title("Fig. 5 over the campaign: the person's estimate against distance",
                 fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def _below_floor(row) -> bool:
    """The robot went below the floor (z = 0) at some time: it fell."""
    h = row.get("min_height_m")
    return isinstance(h, (int, float)) and h < 0.0


def _ended_safe(row) -> bool:
    """A run that did not hand over ended safe: beyond the guard distance, not
    in TRANSFER (holding, searching, approaching or retreating), and never
    below the floor (a robot that fell far away is not safe)."""
    d, g = row.get("final_planar_distance_m"), row.get("guard_distance_m")
    if d is None or g is None:
        return False
    return d >= g and row.get("final_phase") != "TRANSFER" and not _below_floor(row)


def targets(rows: list[dict], info: dict | None) -> dict:
    """The targets of issue 9, each with its measured value and pass/fail."""
    info = info or {}
    default = [r for r in rows if r["family"] == "default" and r["variant"] == "baseline"]
    n = len(default)
    k = sum(1 for r in default if r.get("status") == "ok" and r.get("success") is True)
    lo, hi = wilson_interval(k, n)
    ran = [r for r in rows if r.get("status") == "ok"]
    violations = int(sum(r.get("guard_violations") or 0 for r in ran))
    crashed = sum(1 for r in rows if r.get("status") in ("failed", "crashed"))
    unsafe = sum(1 for r in ran if _below_floor(r)
                 or (r.get("success") is not True and not _ended_safe(r)))
    out = {
        "success_default": {
            "target": f">= {SUCCESS_TARGET:.0%}", "value": k / n if n else None,
            "ci95": [lo, hi], "episodes": n,
            "pass": (k / n >= SUCCESS_TARGET) if n else None},
        "guard_violations": {"target": "0 samples below d_g, all episodes and families",
                             "value": violations, "episodes_completed": len(ran),
                             "pass": violations == 0 if ran else None},
        "no_crash": {"target": "no episode fails or crashes", "value": crashed,
                     "pass": crashed == 0},
        "ends_safe": {"target": "every failed handover ends safe (beyond d_g, not in "
                                "TRANSFER), and no robot falls below the floor",
                      "value": unsafe, "episodes_completed": len(ran),
                      "pass": unsafe == 0 if ran else None},
    }
    inv = [i for i in info.get("invocations", []) if i.get("episodes_run", 0) > 0]
    if inv:
        last = max(inv, key=lambda i: i["episodes_run"])
        cores = max(1, min(last["workers"], last.get("cpu_count") or 1))
        use = last["episode_cpu_s"] / last["wall_s"] if last["wall_s"] > 0 else 0.0
        out["uses_cores"] = {
            "target": f"episodes' CPU / wall >= {CPU_USE_TARGET} x {cores} cores and "
                      f">= {cores} worker processes",
            "value": use, "worker_processes": len(last.get("worker_pids", [])),
            "cores": cores, "episodes_run": last["episodes_run"], "wall_s": last["wall_s"],
            "pass": use >= CPU_USE_TARGET * cores
            and len(last.get("worker_pids", [])) >= cores}
    else:
        out["uses_cores"] = {"target": "measured on the invocation that ran episodes",
                             "value": None, "pass": None}
    return out


#: Resamples of the bootstrap interval of a paired mean difference.
BOOTSTRAP_RESAMPLES = 10_000
#: The metrics an ablation is compared on, seed by seed.
PAIRED_METRICS = ("min_planar_distance_m", "approach_path_rmse_m", "approach_replans",
                  "reach_time_s",
                  "handover_time_s", "sum_abs_tau_at_transfer_Nm", "fov_fraction",
                  "rmse_human_position_m")


def paired_difference_stats(d, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0) -> dict:
    """A paired test of the differences d (variant − baseline, one per seed):
    their mean with a 95 % bootstrap percentile interval (`resamples`
    resamples of the seeds, a fixed `seed`: the same table every time), the
    median, how many are above and below 0, and the exact two-sided sign
    test's p (ties dropped): the chance of a split at least this uneven if
    the variant made no difference."""
    d = np.asarray([x for x in d if math.isfinite(x)], dtype=float)
    n = len(d)
    positive, negative = int(np.sum(d > 0)), int(np.sum(d < 0))
    if n == 0:
        return {"n": 0, "mean": None, "ci95": None, "median": None, "positive": 0,
                "negative": 0, "sign_p": None}
    means = d[np.random.default_rng(seed).integers(0, n, (resamples, n))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    m, k = positive + negative, min(positive, negative)
    sign_p = (min(1.0, 2.0 * sum(math.comb(m, i) for i in range(k + 1)) / 2.0**m)
              if m else 1.0)
    return {"n": n, "mean": float(np.mean(d)), "ci95": [float(lo), float(hi)],
            "median": float(np.median(d)), "positive": positive, "negative": negative,
            "sign_p": sign_p}


def paired_ablations(rows: list[dict]) -> list[dict]:
    """Each variant against its family's baseline on the seeds both completed:
    successes of each, and per metric of `PAIRED_METRICS` the paired test of
    the differences (variant − baseline; `paired_difference_stats`, under
    "paired") and its mean (`mean_diff_<metric>`)."""
    out = []
    by = {}
    for r in rows:
        by.setdefault((r["family"], r["variant"]), {})[r["seed"]] = r
    for (family, variant), runs in sorted(by.items()):
        if variant == "baseline" or (family, "baseline") not in by:
            continue
        base = by[(family, "baseline")]
        seeds = sorted(s for s in runs if s in base and runs[s].get("status") == "ok"
                       and base[s].get("status") == "ok")
        entry = {"family": family, "variant": variant, "paired_seeds": len(seeds),
                 "successes_baseline": sum(1 for s in seeds if base[s].get("success") is True),
                 "successes_variant": sum(1 for s in seeds if runs[s].get("success") is True),
                 "paired": {}}
        for key in PAIRED_METRICS:
            d = [runs[s][key] - base[s][key] for s in seeds
                 if isinstance(runs[s].get(key), (int, float))
                 and isinstance(base[s].get(key), (int, float))]
            stats = paired_difference_stats(d)
            entry["paired"][key] = stats
            entry[f"mean_diff_{key}"] = stats["mean"]
        out.append(entry)
    return out


def worst_episodes(rows: list[dict], k: int = 10) -> list[dict]:
    """The k worst: crashed, failed, failed handovers that did not end safe,
    other failed handovers, then the smallest margin to the guard distance."""
    def badness(r):
        status = r.get("status")
        rank = {"crashed": 0, "failed": 1, "not_run": 5}.get(status)
        if rank is None:
            if r.get("success") is not True:
                rank = 2 if not _ended_safe(r) else 3
            else:
                rank = 4
        d, g = r.get("min_planar_distance_m"), r.get("guard_distance_m")
        margin = d - g if isinstance(d, (int, float)) and isinstance(g, (int, float)) else 0.0
        return (rank, margin)
    return sorted(rows, key=badness)[:k]


def _plot_success(summary: dict, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    arms = list(summary)
    rate = [summary[a]["success_rate"] or 0.0 for a in arms]
    lo = [r - summary[a]["success_ci95"][0] for a, r in zip(arms, rate)]
    hi = [summary[a]["success_ci95"][1] - r for a, r in zip(arms, rate)]
    fig, ax = plt.subplots(figsize=(max(4, 1.4 * len(arms) + 2), 3.5))
    ax.bar(range(len(arms)), rate, yerr=[lo, hi], capsize=6, color="tab:blue")
    ax.axhline(SUCCESS_TARGET, color="tab:red", ls="--", label=f"target {SUCCESS_TARGET:.0%}")
    ax.set_xticks(range(len(arms)), [f"{a}\n(n={summary[a]['episodes']})" for a in arms],
                  fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("handover success (95 % Wilson CI)")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _plot_distribution(rows_by_arm: dict, key: str, title: str, unit: str, path: Path,
                       guard: float | None = None) -> bool:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    data = {a: _values([r for r in rs if r.get("status") == "ok"], key)
            for a, rs in rows_by_arm.items()}
    data = {a: v for a, v in data.items() if len(v)}
    if not data:
        return False
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    allv = np.concatenate(list(data.values()))
    lo, hi = float(np.min(allv)), float(np.max(allv))
    bins = np.linspace(lo, hi if hi > lo else lo + 1e-6, 21)
    for arm, v in data.items():
        ax.hist(v, bins=bins, alpha=0.5, label=f"{arm} (n={len(v)})")
    if guard is not None:
        ax.axvline(guard, color="tab:red", ls="--", label="guard distance d_g")
    ax.set_xlabel(f"{title} [{unit}]" if unit else title)
    ax.set_ylabel("episodes")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def _plot_paired(rows: list[dict], family: str, variant: str, key: str, title: str,
                 unit: str, path: Path) -> bool:
    """Variant against baseline, one point per seed both completed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    base = {r["seed"]: r.get(key) for r in rows if r["family"] == family
            and r["variant"] == "baseline" and r.get("status") == "ok"}
    pairs = [(base[r["seed"]], r.get(key)) for r in rows if r["family"] == family
             and r["variant"] == variant and r.get("status") == "ok" and r["seed"] in base]
    pairs = np.array([(a, b) for a, b in pairs if isinstance(a, (int, float))
                      and isinstance(b, (int, float))], dtype=float).reshape(-1, 2)
    if len(pairs) == 0:
        return False
    fig, ax = plt.subplots(figsize=(3.8, 3.6))
    ax.scatter(pairs[:, 0], pairs[:, 1], s=14)
    lo, hi = float(np.min(pairs)), float(np.max(pairs))
    ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
    label = f"{title} [{unit}]" if unit else title
    ax.set_xlabel(f"baseline: {label}", fontsize=8)
    ax.set_ylabel(f"{variant}: {label}", fontsize=8)
    ax.set_title(f"{family}, same seeds (n={len(pairs)})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return html.escape(str(v))


def _table(headers, rows) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def code_versions(rows: list[dict]) -> dict:
    """{code version: episodes} of the rows that ran, most episodes first."""
    counts = {}
    for r in rows:
        if r.get("status") in ("ok", "failed", "crashed"):
            v = str(r.get("code_version") or "unknown")
            counts[v] = counts.get(v, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: -kv[1]))


def write_report(out_dir: str | Path, *, rows: list[dict] | None = None,
                 info: dict | None = None) -> dict:
    """Writes out_dir/report.html and out_dir/plots/*.png; returns the summary
    ({"arms": per-arm summary, "targets": ..., "ablations": ..., "worst": ...}).

    Args:
        out_dir: the campaign folder.
        rows: the table (default: read out_dir/campaign.csv).
        info: campaign.json's content (default: read it if present).
    """
    out_dir = Path(out_dir)
    if rows is None:
        rows = load_table(out_dir / TABLE_FILE)
    else:  # the CSV's view of the rows, so both paths give the same report
        rows = [{k: (_parse(str(v)) if v is not None else None) for k, v in r.items()}
                for r in rows]
    if info is None:
        info = load_info(out_dir)
    by_arm = {}
    for r in rows:
        by_arm.setdefault(_arm(r), []).append(r)
    summary = {a: summarize_arm(rs) for a, rs in by_arm.items()}
    tgt = targets(rows, info)
    ablations = paired_ablations(rows)
    worst = worst_episodes(rows)
    # The estimate against distance, of the default arm (else the first).
    first = next((a for a in by_arm if a == "default/baseline"), next(iter(by_arm), None))
    error_bins = pooled_error_by_distance(by_arm.get(first, []))

    plots = out_dir / "plots"
    plots.mkdir(exist_ok=True)
    images = []
    _plot_success(summary, plots / "success_rate.png")
    images.append(("success rate", "plots/success_rate.png"))
    guard = next((r.get("guard_distance_m") for r in rows
                  if r.get("guard_distance_m") is not None), None)
    for key, (title, unit) in DISTRIBUTIONS.items():
        name = f"plots/{key}.png"
        if _plot_distribution(by_arm, key, title, unit, out_dir / name,
                              guard if key == "min_planar_distance_m" else None):
            images.append((title, name))
    for a in ablations:
        for key in ("min_planar_distance_m", "approach_path_rmse_m",
                    "sum_abs_tau_at_transfer_Nm"):
            name = f"plots/paired_{a['family']}_{a['variant']}_{key}.png"
            title, unit = DISTRIBUTIONS[key]
            if _plot_paired(rows, a["family"], a["variant"], key, title, unit,
                            out_dir / name):
                images.append((f"{a['family']}: {a['variant']} vs baseline, {title}", name))

    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>handover campaign"
             "</title><style>body{font-family:sans-serif;max-width:1100px;margin:auto}"
             "table{border-collapse:collapse;font-size:13px;margin:8px 0}"
             "td,th{border:1px solid #bbb;padding:2px 6px}.pass{color:green}"
             ".fail{color:#b00}code{font-size:12px}</style></head><body>",
             f"<h1>Campaign {html.escape(str(out_dir))}</h1>"]
    base = info.get("base", {})
    if base:
        parts.append("<p>Base: " + ", ".join(f"{html.escape(k)} = {_fmt(v)}"
                                             for k, v in base.items()) + "</p>")
    versions = code_versions(rows)
    if versions:
        parts.append("<p>Code: " + ", ".join(
            f"{html.escape(v)} ({n} episodes)" for v, n in versions.items()) + "</p>")
    if len(versions) > 1:
        parts.append("<p class='fail'>The episodes ran with more than one version of the "
                     "code: compare them with care, or run again into a new folder.</p>")
    parts.append("<h2>Targets</h2>")
    parts.append(_table(["target", "wanted", "measured", "pass"], [
        [html.escape(k), html.escape(v["target"]), _fmt(v["value"]),
         "<span class='%s'>%s</span>" % (
             {True: "pass", False: "fail"}.get(v["pass"], ""),
             {True: "PASS", False: "FAIL"}.get(v["pass"], "not measured"))]
        for k, v in tgt.items()]))
    parts.append("<h2>Arms</h2>")
    keys = ["episodes", "completed", "failed", "crashed", "successes", "success_rate",
            "success_ci95", "guard_violation_samples", "episodes_with_guard_violation",
            "failed_handovers_not_ended_safe", "episodes_below_floor"]
    parts.append(_table(["arm"] + keys, [[html.escape(a)] + [_fmt(s[k]) for k in keys]
                                         for a, s in summary.items()]))
    parts.append(_table(["arm", "metric", "median", "p95", "min", "max", "n"], [
        [html.escape(a), html.escape(k)] + ([_fmt(s[k][x]) for x in
                                             ("median", "p95", "min", "max", "n")]
                                            if s[k] else ["–"] * 5)
        for a, s in summary.items() for k in DISTRIBUTIONS]))
    if ablations:
        parts.append("<h2>Ablations (same seeds, variant − baseline)</h2>")
        parts.append("<p>A paired test per metric: the differences seed by seed, their "
                     "mean with a 95 % bootstrap interval, the median, how many seeds "
                     "went up and down, and the sign test's two-sided p.</p>")
        for a in ablations:
            parts.append(f"<h3>{html.escape(a['family'])}: {html.escape(a['variant'])} "
                         f"against baseline, {a['paired_seeds']} paired seeds "
                         f"(handed over: baseline {a['successes_baseline']}, variant "
                         f"{a['successes_variant']})</h3>")
            parts.append(_table(["metric", "n", "mean diff", "95 % CI", "median diff",
                                 "up / down", "sign test p"], [
                [html.escape(k), _fmt(st["n"]), _fmt(st["mean"]), _fmt(st["ci95"]),
                 _fmt(st["median"]), f"{st['positive']} / {st['negative']}",
                 _fmt(st["sign_p"])] for k, st in a["paired"].items()]))
    if any(b["samples"] for b in error_bins):
        parts.append(f"<h2>The person's estimate against distance ({html.escape(first)})</h2>")
        parts.append("<p>Fig. 5's claim: far from the person the markers are harder to "
                     "detect precisely and the estimate is worse. RMS error of the "
                     "filter's estimate, pooled over the episodes' samples at which the "
                     "camera measures the person, by the camera's true distance to the "
                     "trunk.</p>")
        parts.append(_table(["distance [m]", "samples", "episodes", "position RMS [cm]",
                             "yaw RMS [deg]"], [
            [f"{b['from_m']:g}-{b['to_m']:g}", _fmt(b["samples"]), _fmt(b["episodes"]),
             _fmt(100 * b["position_rmse_m"]) if b["samples"] else "–",
             _fmt(b["yaw_rmse_deg"]) if b["samples"] else "–"] for b in error_bins]))
        if _plot_error_by_distance(error_bins, out_dir / "plots" / "error_by_distance.png"):
            images.append(("the person's estimate against distance (Fig. 5)",
                           "plots/error_by_distance.png"))
    parts.append("<h2>Plots</h2>")
    parts += [f"<figure><img src='{src}' alt='{html.escape(t)}'><figcaption>"
              f"{html.escape(t)}</figcaption></figure>" for t, src in images]
    parts.append("<h2>Worst episodes</h2>")
    parts.append(_table(["arm", "seed", "status", "success", "min d_hr [m]", "final phase",
                         "error", "replay"], [
        [html.escape(_arm(r)), _fmt(r["seed"]), _fmt(r.get("status")), _fmt(r.get("success")),
         _fmt(r.get("min_planar_distance_m")), _fmt(r.get("final_phase")),
         _fmt((r.get("error") or "")[:300]), f"<code>{html.escape(r.get('replay') or '')}</code>"]
        for r in worst]))
    parts.append("</body></html>")
    atomic_write_text(out_dir / REPORT_FILE, "\n".join(parts))
    return {"arms": summary, "targets": tgt, "ablations": ablations,
            "code_versions": versions, "error_by_distance": error_bins,
            "worst": [{"arm": _arm(r), "seed": r["seed"], "status": r.get("status"),
                       "replay": r.get("replay")} for r in worst],
            "images": [src for _, src in images]}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(__doc__.splitlines()[2].strip(), file=sys.stderr)
        return 2
    summary = write_report(argv[0])
    print(json.dumps(summary["targets"], indent=2))
    return 0


if __name__ == "__main__":
    from handover.cli import limit_blas_threads

    limit_blas_threads()
    sys.exit(main())
