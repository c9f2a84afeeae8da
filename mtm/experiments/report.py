"""``mtm report DIR... --out REPORT_DIR``: markdown tables and PNG plots from the runs' ``result.json`` files.

One table per (experiment, task): a row per (variant, N) with the mean and the sample standard deviation over its
seeds of every metric the recipe names, the floor's row (constant velocity or zero-velocity, measured in the same
harness) and the headline metric as a ratio to it, then the paper's or the literature's numbers the recipe cites,
then each of the recipe's claims, said to hold or not with its numbers. One PNG per (experiment, task): the metrics
against N (``plot = "n"``), against the horizon (``"horizon"``), or as bars (``"bar"``), each seed's value shown.
"""

from __future__ import annotations

import json
import math
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..config import ConfigError
from ..shipped import shipped_weights
from .recipe import BASELINE_MODELS, Recipe, Task, recipe_from_dict

REF_STYLES = (":", "-.", (0, (1, 3)), (0, (5, 2, 1, 2, 1, 2)))  # published numbers, one line style each


def lookup(result: dict[str, Any], key: str) -> Any:
    """The value at a dotted key (``action_mean.mpjpe_ms.1000``) of a result, or None."""
    cur: Any = result
    for part in key.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return None
        cur = cur[part]
    return cur


def collect(dirs: Sequence[str | Path]) -> list[dict[str, Any]]:
    """Every ``DIR/<run>/result.json`` of the given folders (a damaged one is a one-line error naming it)."""
    out = []
    for d in dirs:
        d = Path(d)
        if not d.is_dir():
            raise ConfigError("not a folder of experiment runs", d)
        for path in sorted(d.glob("*/result.json")):
            try:
                obj = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
                raise ConfigError(f"cannot read a run result ({type(e).__name__})", path) from None
            if not isinstance(obj, dict) or not all(k in obj for k in ("experiment", "task", "variant", "recipe")):
                raise ConfigError("not an mtm experiment result (no experiment, task, variant or recipe)", path)
            obj["_path"] = str(path)
            out.append(obj)
    return out


def _stats(values: Sequence[float]) -> tuple[float | None, float | None]:
    v = [float(x) for x in values if isinstance(x, (int, float)) and math.isfinite(x)]
    if not v:
        return None, None
    mean = sum(v) / len(v)
    sd = math.sqrt(sum((x - mean) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else None
    return mean, sd


def _decimals(v: float) -> int:
    return 1 if abs(v) >= 10 else 3


def _fmt(v: float | None, sd: float | None = None) -> str:
    if v is None:
        return "-"
    d = _decimals(v)
    return f"{v:.{d}f}" + (f" ± {sd:.{d}f}" if sd is not None else "")


def _apart(a: float, b: float) -> tuple[str, str]:
    """``a`` and ``b`` as :func:`_fmt` writes them, with more decimals (up to 6) where those would look alike."""
    decimals = _decimals(a)
    while decimals < 6 and f"{a:.{decimals}f}" == f"{b:.{decimals}f}" and a != b:
        decimals += 1
    return f"{a:.{decimals}f}", f"{b:.{decimals}f}"


class Group:
    """The results of one (experiment, task), with the recipe's task table (from the newest result)."""

    def __init__(self, experiment: str, task: str, results: list[dict[str, Any]]):
        self.experiment, self.task, self.results = experiment, task, results
        newest = max(results, key=lambda r: (Path(r["_path"]).stat().st_mtime, r["_path"]))
        tables = newest["recipe"].get("tables", {})
        recipe: Recipe = recipe_from_dict(tables, experiment, f"{newest['_path']} recipe")
        if task not in recipe.task:
            raise ConfigError(f"its recipe has no task {task!r}", newest["_path"])
        self.spec: Task = recipe.task[task]
        self.order = [v.name for v in recipe.variants_of(task)]
        self.recipe = recipe
        self.labels = self.spec.labels or [m.split(".")[-1] if m.split(".")[-1] not in ("ade", "fde") else
                                           m.split(".")[-1].upper() for m in self.spec.metrics]
        self.quick = any(r.get("quick") for r in results)

    def rows(self) -> list[tuple[str, int | None, list[dict[str, Any]]]]:
        """(variant, n, results over seeds), in the recipe's variant order, then by N."""
        by: dict[tuple[str, int | None], list[dict[str, Any]]] = {}
        for r in self.results:
            by.setdefault((r["variant"], r.get("n")), []).append(r)
        rank = {v: i for i, v in enumerate(self.order)}
        keys = sorted(by, key=lambda k: (rank.get(k[0], len(rank)), k[0], -1 if k[1] is None else k[1]))
        return [(v, n, sorted(by[(v, n)], key=lambda r: (r.get("seed") is None, r.get("seed") or 0)))
                for v, n in keys]

    def value(self, variant: str, n: int | None, metric: str) -> tuple[float | None, float | None, list[float]]:
        """Mean, sd and the per-seed values of ``metric`` for (variant, n); a baseline (no N) answers every N."""
        rs = [r for r in self.results if r["variant"] == variant and r.get("n") in (n, None)]
        exact = [r for r in rs if r.get("n") == n]
        rs = exact or rs
        vals = [v for r in rs if isinstance(v := lookup(r, metric), (int, float))]
        return (*_stats(vals), vals)

    def floor(self, metric: str) -> float | None:
        return self.value(self.spec.floor, None, metric)[0] if self.spec.floor else None


def _weights_line(d: dict[str, Any]) -> str:
    """Where a task's runs started: shipped weights by name (with their model card), or a checkpoint file."""
    name = d["weights"]
    if name in shipped_weights():
        return f"\nStarts from the shipped weights `{name}` ({d['steps']:,} pre-training steps; mtm/weights/{name}.md)."
    return f"\nStarts from the checkpoint `{name}` ({d['steps']:,} pre-training steps)."


def _table(g: Group) -> list[str]:
    t = g.spec
    head = t.headline or t.metrics[0]
    def chosen(r: dict[str, Any]) -> bool:  # scored from best.pt, whose step the result records
        return str(r.get("checkpoint") or "").endswith("/best.pt") and "checkpoint_step" in r

    kept = any(map(chosen, g.results))
    cols = ["variant", "N", "seeds", *g.labels] + ([f"{g.labels[t.metrics.index(head)]} / floor"] if t.floor else []) + \
        ["steps"] + (["best.pt at step"] if kept else []) + ["train min"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    floor_head = g.floor(head)
    for variant, n, rs in g.rows():
        model = rs[0].get("model", "")
        cells = [f"{variant} (floor)" if variant == t.floor else variant, "-" if n is None else str(n)]
        seeds = [r.get("seed") for r in rs if r.get("seed") is not None]
        cells.append(", ".join(map(str, seeds)) if seeds else "-")
        for m in t.metrics:
            mean, sd, _ = g.value(variant, n, m)
            cells.append(_fmt(mean, sd))
        if t.floor:
            mean = g.value(variant, n, head)[0]
            cells.append(f"{mean / floor_head:.3f}" if mean is not None and floor_head else "-")
        steps, mins = _stats([r.get("steps", 0) for r in rs]), _stats([r.get("minutes", 0.0) for r in rs])
        trained = model not in BASELINE_MODELS and steps[0]
        cells.append(f"{steps[0]:.0f}" if trained else "-")
        if kept:  # per seed: the step whose weights were scored (0: the starting weights)
            at = [r["checkpoint_step"] for r in rs if chosen(r)]
            cells.append(", ".join(map(str, at)) if trained and at else "-")
        cells.append(f"{mins[0]:.2f}" if trained else "-")
        lines.append("| " + " | ".join(cells) + " |")
    for ref in t.reference:
        cells = [f"*{ref.name}*", "", ""] + [_fmt(ref.values.get(m)) for m in t.metrics]
        if t.floor:
            cells.append("")
        lines.append("| " + " | ".join(cells + [""] * (3 if kept else 2)) + " |")
    return lines


def _claims(g: Group) -> list[str]:
    lines = []
    sizes = sorted({r["n"] for r in g.results if r.get("n") is not None}) or [None]
    for c in g.spec.claim:
        checks = []
        for n in sizes:
            if n is not None and (n < c.n_min or (c.n_max and n > c.n_max)):
                continue
            (a, sd_a, seeds_a), (b, sd_b, _) = g.value(c.variant, n, c.metric), g.value(c.than, n, c.metric)
            if a is None or b is None:
                continue
            ok = a < b * c.factor if c.factor == 1 else a <= b * c.factor
            where = f"N = {n}: " if n is not None else ""
            bar = b * c.factor
            # two values that round alike are shown with more digits, so the verdict is visible in the text
            a_txt, bar_txt = _apart(a, bar)
            b_txt = bar_txt if c.factor == 1 else _fmt(b)
            # a difference no larger than the seeds' sample standard deviation decides nothing
            spread = max(sd_a or 0.0, (sd_b or 0.0) * c.factor)
            within = spread > 0 and abs(a - bar) <= spread
            one_seed = spread == 0 and len(seeds_a) < 2  # no spread to judge the margin by
            state = "inconclusive" if within or one_seed else "holds" if ok else "fails"
            checks.append((state, f"{where}{a_txt} vs {b_txt}" + (f" x {c.factor:g} = {bar_txt}"
                                                                if c.factor != 1 else "")
                           + (" (inconclusive: within the seeds' spread)" if within else
                              " (inconclusive: one seed, no spread)" if one_seed else "")))
        if not checks:
            lines.append(f"- {c.text}: **not measured** (no results for {c.variant} and {c.than})")
            continue
        lines.append(f"- {c.text} ({c.metric}, {c.variant} vs {c.than}): **{_verdict([s for s, _ in checks])}**; "
                     + "; ".join(("not met at " if s == "fails" else "") + text for s, text in checks) + ".")
    return lines


def _verdict(states: list[str]) -> str:
    """A claim over its sizes: each holds, fails, or is inconclusive (a margin within the seeds' spread, or one
    seed of the variant and no spread on either side)."""
    if all(s == "holds" for s in states):
        return "holds"
    if all(s == "fails" for s in states):
        return "does not hold"
    if "holds" in states:
        return "holds only in part"
    return "does not hold; inconclusive in part" if "fails" in states else "inconclusive"


def _plot(g: Group, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = g.spec
    if t.plot == "horizon":
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        axes = [ax]
        _plot_horizons(g, ax)
    else:
        metrics = t.metrics[:4]
        fig, grid = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.8), squeeze=False)
        axes = list(grid[0])
        for ax, m, label in zip(axes, metrics, g.labels):
            (_plot_by_n if t.plot == "n" else _plot_bars)(g, ax, m)
            floor = g.floor(m)
            if floor is not None:
                ax.axhline(floor, ls="--", color="gray", label=f"{t.floor} (floor)")
            for i, ref in enumerate(ref for ref in t.reference if ref.plot and m in ref.values):
                ax.axhline(ref.values[m], ls=REF_STYLES[i % len(REF_STYLES)], color="k", lw=0.8, label=ref.name)
            ax.set_title(label, fontsize=9)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[-1].legend(fontsize=6, loc="best")
    fig.suptitle(f"{g.experiment} / {g.task}" + (" (--quick: synthetic smoke run)" if g.quick else ""), fontsize=10)
    fig.tight_layout()
    from ..outputs import write_atomic

    write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)


def _plot_horizons(g: Group, ax: Any) -> None:
    """One line per variant (and N) over the metrics taken as horizons, with the references."""
    t = g.spec
    x = [float(m.split(".")[-1]) if m.split(".")[-1].replace(".", "").isdigit() else i
         for i, m in enumerate(t.metrics)]
    for variant, n, rs in g.rows():
        stats = [g.value(variant, n, m) for m in t.metrics]
        means = [s[0] if s[0] is not None else math.nan for s in stats]
        sds = [s[1] or 0.0 for s in stats]
        style = "--" if variant == t.floor else "-"
        label = variant + (f" N={n}" if n is not None else "") + (f" ({len(rs)} seeds)" if len(rs) > 1 else "")
        ax.errorbar(x, means, yerr=sds, fmt=style + "o", ms=3, capsize=2, label=label)
    for i, ref in enumerate(ref for ref in t.reference if ref.plot):
        ys = [ref.values.get(m, math.nan) for m in t.metrics]
        ax.plot(x, ys, REF_STYLES[i % len(REF_STYLES)], color="gray", label=ref.name)
    ax.set_xlabel("horizon" + (" (ms)" if all(isinstance(v, float) for v in x) else ""))
    ax.set_ylabel(t.ylabel or ("MPJPE (mm)" if "mpjpe" in t.metrics[0] else g.labels[0]))


def _plot_by_n(g: Group, ax: Any, m: str) -> None:
    """Metric ``m`` against the training size N, one line per variant, each seed a dot."""
    rows = g.rows()
    for variant in dict.fromkeys(v for v, n, _ in rows if n is not None):
        ns = sorted({n for v, n, _ in rows if v == variant and n is not None})
        st = [g.value(variant, n, m) for n in ns]
        ax.errorbar(ns, [s[0] if s[0] is not None else math.nan for s in st], yerr=[s[1] or 0 for s in st],
                    fmt="-o", ms=3, capsize=3, label=variant)
        for n, s in zip(ns, st):
            ax.scatter([n] * len(s[2]), s[2], s=8, alpha=0.4, color=ax.lines[-1].get_color())
    ns = sorted({n for _, n, _ in rows if n is not None})
    if ns:
        ax.set_xscale("log")
        ax.set_xticks(ns, [str(n) for n in ns])
        ax.minorticks_off()
    ax.set_xlabel("N (training samples)")


def _plot_bars(g: Group, ax: Any, m: str) -> None:
    """Metric ``m`` as one bar per variant (and N), each seed a dot."""
    rows = g.rows()
    names = [v + (f"\nN={n}" if n is not None else "") for v, n, _ in rows]
    st = [g.value(v, n, m) for v, n, _ in rows]
    ax.bar(range(len(rows)), [s[0] if s[0] is not None else 0 for s in st], yerr=[s[1] or 0 for s in st],
           capsize=3, color=["lightgray" if v == g.spec.floor else "C0" for v, _, _ in rows])
    for i, s in enumerate(st):
        ax.scatter([i] * len(s[2]), s[2], s=8, color="k", zorder=3)
    ax.set_xticks(range(len(rows)), names, rotation=30, ha="right", fontsize=7)


def write_report(dirs: Sequence[str | Path], out: str | Path, command: str | None = None) -> list[Path]:
    """Tables (``OUT/report.md``) and plots (``OUT/<experiment>.<task>.png``) of every run under ``dirs``;
    returns the files written."""
    from ..outputs import check_writable_folder, write_text_atomic, writing

    results = collect(dirs)
    if not results:
        raise ConfigError(f"no DIR/<run>/result.json under {', '.join(map(str, dirs))}")
    out = Path(out)
    check_writable_folder(out)
    with writing(out):
        out.mkdir(parents=True, exist_ok=True)
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["experiment"], r["task"]), []).append(r)
    cmd = command or "mtm report " + " ".join(shlex.quote(str(d)) for d in dirs) + f" --out {shlex.quote(str(out))}"
    md = ["# Experiment results", "", f"Made by `{cmd}` from {len(results)} runs. Each cell is the mean ± the sample "
          "standard deviation over the seeds listed (one seed: no spread); the floor is measured in the same harness "
          "on the same test windows; rows in italics are published numbers (their source is given below the table).",
          ""]
    written = []
    for (exp, task), rs in sorted(groups.items()):
        g = Group(exp, task, rs)
        first = rs[0]
        md += [f"## {exp}: {task}", ""]
        if g.quick:
            md += ["**--quick: synthetic data, two training steps: these numbers say nothing about the model.**", ""]
        md.append(f"{g.recipe.experiment.description}".strip())
        md += ["", f"Test: {first.get('dataset')}/{first.get('test_split')}/{first.get('setting')}, "
               f"{first.get('samples')} samples"
               + (f" ({'HRI 256 windows per action' if first.get('hri_windows') else 'every window'})"
                  if "hri_windows" in first else "") + ".", ""]
        md += _table(g)
        for ref in g.spec.reference:
            md.append(f"\n*{ref.name}*: {ref.source}")
        pre = {json.dumps(r["pretrain"], sort_keys=True) for r in rs if r.get("pretrain")}
        for p in sorted(pre):
            d = json.loads(p)
            md.append(_weights_line(d) if d.get("weights") else
                      f"\nPre-training {d['name']} (train/pretrain-{d['name']}-{d['key']}): {d['steps']} steps, "
                      f"{d['minutes']:.1f} min.")
        claims = _claims(g)
        if claims:
            md += ["", "Claims:", "", *claims]
        png = out / f"{exp}.{task}.png"
        _plot(g, png)
        written.append(png)
        md += ["", f"![{exp} {task}]({png.name})", ""]
    report = out / "report.md"
    write_text_atomic(report, "\n".join(md).rstrip() + "\n")
    return [report, *written]
