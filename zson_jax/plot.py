"""`python -m zson_jax.plot run_dir=DIR [run_dir=DIR ...] [out=FILE.png] [x=episodes] [smooth=5] [seeds=band]`:
learning curves of training runs on shared axes, one legend entry per run.

Panels: the training success rate, episode length and reward per step, the losses, the policy's entropy (all
from metrics.jsonl, a point per logged chunk, smoothed over `smooth` points), and the evaluations made during
training (eval_every; SR and SPL per class group, on the test scenes, round markers, or, for eval_scenes=val,
the validation scenes, square markers and dashed; unseen solid or dashed, seen dotted or dash-dotted). A sweep directory (one with sweep.json) stands for its members; members that differ only in seed are
drawn as their mean with the range over seeds shaded (`seeds=band`, the default) or one line per seed
(`seeds=lines`).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from zson_jax.config import key_values, parse_overrides
from zson_jax.errors import UserError, cli, closest


@dataclasses.dataclass
class PlotConfig:
    run_dir: str = ""  # given once per run to compare
    out: str = ""  # default: the first run_dir's curves.png
    x: str = "episodes"  # episodes, env_steps or update
    smooth: int = 5  # points of the trailing mean
    seeds: str = "band"  # band (mean and range over seeds) or lines


X_AXES = ("episodes", "env_steps", "update")
TRAIN_PANELS = (("train_SR", "training SR (%)"), ("train_ep_len", "training episode length"),
                ("reward_per_step", "reward per step"), ("loss", "loss (policy, value dashed)"),
                ("entropy", "policy entropy"))


def parse(argv: list[str]) -> tuple[list[Path], dict]:
    pairs = key_values(PlotConfig, argv)  # run_dir may repeat; the other keys typed and checked as usual
    runs = [Path(v) for k, v in pairs if k == "run_dir"]
    opts = dataclasses.asdict(parse_overrides(PlotConfig, [f"{k}={v}" for k, v in pairs if k != "run_dir"]))
    if not runs:
        raise UserError("pass run_dir=DIR (a training run or a sweep), once per run to compare")
    if opts["x"] not in X_AXES:
        raise UserError(f"x={opts['x']!r}: must be one of {', '.join(X_AXES)}" + closest(opts["x"], X_AXES))
    if opts["seeds"] not in ("band", "lines"):
        raise UserError(f"seeds={opts['seeds']!r}: must be band or lines")
    if opts["smooth"] < 1:
        raise UserError(f"smooth={opts['smooth']}: must be positive")
    return runs, opts


def read_metrics(d: Path) -> list[dict]:
    path = d / "metrics.jsonl"
    if not path.exists():
        raise UserError(f"{d} is not a run directory with training records (no metrics.jsonl)")
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            raise UserError(f"{path}, line {i}: not a JSON record")
        if not isinstance(row, dict) or "episodes" not in row:
            raise UserError(f"{path}, line {i}: not a training record (no 'episodes')")
        rows.append(row)
    if not rows:
        raise UserError(f"{path} is empty: the run has not finished a chunk yet")
    return rows


def curves(runs: list[Path]) -> list[dict]:
    """[{"label", "seeds": [(seed, rows)]}]: one entry per run, or per sweep group of members that differ only
    in seed."""
    out = []
    for d in runs:
        if not d.is_dir():
            raise UserError(f"run_dir={str(d)!r}: no such directory")
        if (d / "sweep.json").exists():
            try:
                members = json.loads((d / "sweep.json").read_text())["members"]
            except (json.JSONDecodeError, KeyError, TypeError):
                raise UserError(f"{d / 'sweep.json'} is not a sweep record")
            groups: dict[str, list] = {}
            for m in members:
                if not (d / m["dir"] / "metrics.jsonl").exists():
                    continue  # a member the sweep has not reached yet
                rest = {k: v for k, v in m["settings"].items() if k != "seed"}
                label = ",".join(f"{k}={v}" for k, v in rest.items()) or d.name
                groups.setdefault(label, []).append((m["settings"].get("seed", "?"), read_metrics(d / m["dir"])))
            if not groups:
                raise UserError(f"the sweep {d} has no member with training records yet")
            out += [{"label": label, "seeds": seeds} for label, seeds in groups.items()]
        else:
            seed = "?"
            if (d / "config.json").exists():
                seed = json.loads((d / "config.json").read_text()).get("seed", "?")
            out.append({"label": d.name, "seeds": [(seed, read_metrics(d))]})
    return out


def trailing_mean(y, n: int):
    """The mean of each point and the n - 1 before it (fewer at the start)."""
    import numpy as np

    y = np.asarray(y, float)
    c = np.concatenate([[0.0], np.cumsum(y)])
    i = np.arange(1, len(y) + 1)
    k = np.minimum(i, n)
    return (c[i] - c[i - k]) / k


def eval_series(rows: list[dict], x: str):
    """{(key, group, metric): (xs, ys)} of the evaluations during training (eval = test scenes, eval_val = val)."""
    out: dict = {}
    for r in rows:
        for key in ("eval", "eval_val"):
            for group, res in (r.get(key) or {}).items():
                if not res:
                    continue
                for metric in ("SR", "SPL"):
                    xs, ys = out.setdefault((key, group, metric), ([], []))
                    xs.append(r[x])
                    ys.append(res[metric])
    return out


def _short_count(v, _pos=None) -> str:
    """A tick's count as 250k or 1.5M (0 as 0)."""
    a = abs(v)
    if a >= 1e6:
        return f"{v / 1e6:g}M"
    if a >= 1e3:
        return f"{v / 1e3:g}k"
    return f"{v:g}"


def draw(entries: list[dict], opts: dict, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    x, n = opts["x"], opts["smooth"]
    has_eval = any(eval_series(rows, x) for e in entries for _, rows in e["seeds"])
    panels = list(TRAIN_PANELS) + ([("eval_SR", "evaluation SR (%)"), ("eval_SPL", "evaluation SPL (%)")]
                                   if has_eval else [])
    cols = 4 if has_eval else 3
    rows_n = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(5 * cols, 3.6 * rows_n), squeeze=False)
    axes = axes.ravel()
    colours = plt.get_cmap("tab10")
    for ci, e in enumerate(entries):
        colour = colours(ci % 10)
        band = opts["seeds"] == "band" and len(e["seeds"]) > 1
        for pi, (key, title) in enumerate(panels):
            ax = axes[pi]
            if key.startswith("eval_"):
                metric = key[5:]
                # line style by group, marker by scene set: a run that evaluates on both shows four lines apart
                styles = {("eval", "unseen"): ("-", "o"), ("eval", "seen"): (":", "o"),
                          ("eval_val", "unseen"): ("--", "s"), ("eval_val", "seen"): ("-.", "s")}
                for where in ("eval", "eval_val"):
                    for group in ("unseen", "seen"):
                        series = [eval_series(rows, x).get((where, group, metric)) for _, rows in e["seeds"]]
                        series = [s for s in series if s]
                        if not series:
                            continue
                        tag = f"{e['label']} {group}" + (" (val)" if where == "eval_val" else "")
                        style, marker = styles[where, group]
                        _plot(ax, series, band, colour, tag, style, marker=marker, smooth=1)
                continue
            keys = (key, "value_loss") if key == "loss" else (key,)
            for k, style in zip(keys, ("-", "--")):
                series = [([r[x] for r in rows if k in r], [r[k] for r in rows if k in r]) for _, rows in e["seeds"]]
                label = e["label"] + (f" ({len(e['seeds'])} seeds)" if len(e["seeds"]) > 1 else "")
                _plot(ax, series, band, colour, label if (pi == 0 and style == "-") else None, style, smooth=n)
    for pi, (key, title) in enumerate(panels):
        axes[pi].set_title(title, fontsize=10)
        axes[pi].set_xlabel(x.replace("_", " "))
        axes[pi].xaxis.set_major_formatter(FuncFormatter(_short_count))  # full counts run together at 10^5 and up
        axes[pi].grid(alpha=0.3)
    for ax in axes[len(panels):]:
        ax.axis("off")
    axes[0].legend(fontsize=7, loc="best")
    if has_eval:
        axes[len(TRAIN_PANELS)].legend(fontsize=6, loc="best")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _plot(ax, series, band, colour, label, style, marker=None, smooth=1):
    import numpy as np

    if band:
        lo = max(min(s[0]) for s in series)
        hi = min(max(s[0]) for s in series)
        if hi > lo:  # the mean over seeds on the x range they share, the range over seeds shaded
            grid = np.linspace(lo, hi, 200)
            ys = np.stack([np.interp(grid, s[0], trailing_mean(s[1], smooth)) for s in series])
            ax.plot(grid, ys.mean(0), style, color=colour, label=label, lw=1.4)
            ax.fill_between(grid, ys.min(0), ys.max(0), color=colour, alpha=0.18, lw=0)
            return
    for i, (xs, ys) in enumerate(series):
        ax.plot(xs, trailing_mean(ys, smooth), style, color=colour, label=label if i == 0 else None, lw=1.1,
                marker=marker, ms=3)


@cli
def main(argv) -> int:
    runs, opts = parse(argv)
    entries = curves(runs)
    out = Path(opts["out"]) if opts["out"] else runs[0] / "curves.png"
    if out.suffix.lower() != ".png":
        raise UserError(f"out={str(out)!r}: the picture is written as PNG (name it FILE.png)")
    draw(entries, opts, out)
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
