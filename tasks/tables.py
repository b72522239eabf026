"""Tables and figures beside the paper's published numbers (conf/zhang2016_results.json, a copy of
../shared/reference/zhang2016_results.json that travels with the code: a Ray job's working directory,
an installed package)."""
from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PUBLISHED = ROOT / "conf" / "zhang2016_results.json"


def published_path() -> Path:
    """The file the paper's numbers are read from: PUBLISHED_RESULTS, else the copy in conf/."""
    return Path(os.environ.get("PUBLISHED_RESULTS") or PUBLISHED)


def published_results() -> dict:
    """The paper's numbers: the file PUBLISHED_RESULTS names, else the copy in conf/."""
    path = published_path()
    if not path.is_file():
        raise FileNotFoundError(f"PUBLISHED_RESULTS: {path} does not exist (unset it to use {PUBLISHED})")
    return json.loads(path.read_text())


def _table1(key: str) -> dict[tuple[float, float], float]:
    """(sigma, phi) -> the published Table 1's `key` grid."""
    t = published_results()["table1_ipe_grid"]
    return {(float(s), float(p)): float(t[key][i][j]) for i, s in enumerate(t["sigma"]) for j, p in enumerate(t["phi"])}


def published_table1() -> dict[tuple[float, float], float]:
    return _table1("accuracy")


def published_table1_corr() -> dict[tuple[float, float], float]:
    """Table 1's correlation with humans, which the paper gives only as cell shading: each cell's bin
    lower bound (>= 0.45, 0.54, 0.56, 0.58, 0.60)."""
    return _table1("human_correlation_lower_bound")


def _fmt(v, digits=1) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def grid_markdown(rows: list[dict], key: str, title: str, published: dict | None = None, digits: int = 1,
                  bound: dict | None = None) -> str:
    """A sigma (rows) x phi (columns) Markdown table of rows[key] with `digits` decimals; with `published`,
    each cell reads 'ours (paper, difference)'; with `bound` (the paper's bin lower bounds), 'ours (paper
    >= bound)'."""
    sigmas = sorted({r["sigma"] for r in rows})
    phis = sorted({r["phi"] for r in rows})
    val = {(r["sigma"], r["phi"]): r.get(key) for r in rows}
    out = [f"**{title}**", "", "| sigma \\ phi | " + " | ".join(f"{p:g}" for p in phis) + " |",
           "|---" * (len(phis) + 1) + "|"]
    for s in sigmas:
        cells = []
        for p in phis:
            v = val.get((s, p))
            if published and (s, p) in published and v is not None:
                cells.append(f"{_fmt(v, digits)} ({published[(s, p)]:.1f}, {v - published[(s, p)]:+.1f})")
            elif bound and (s, p) in bound and v is not None:
                cells.append(f"{_fmt(v, digits)} (paper >= {bound[(s, p)]:.2f})")
            else:
                cells.append(_fmt(v, digits))
        out.append(f"| {s:g} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def rows_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    keys = list(dict.fromkeys(k for r in rows for k in r))
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def heatmap_png(grids: dict[str, list[dict]], key: str = "acc_all") -> bytes:
    """One accuracy heat-map per grid (title -> rows), the published Table 1 first."""
    fig = heatmap_figure(grids, key)  # selects the Agg backend before pyplot is imported here
    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def heatmap_figure(grids: dict[str, list[dict]], key: str = "acc_all"):
    """The heat-maps' matplotlib figure (heatmap_png's picture)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pub = published_table1()
    panels = {"paper (Table 1)": [{"sigma": s, "phi": p, key: v} for (s, p), v in pub.items()], **grids}
    # constrained: room for every panel's own sigma label and ticks (they overlapped the panel to the left)
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.2), squeeze=False, layout="constrained")
    for ax, (title, rows) in zip(axes[0], panels.items()):
        sigmas = sorted({r["sigma"] for r in rows})
        phis = sorted({r["phi"] for r in rows})
        m = np.full((len(sigmas), len(phis)), np.nan)
        for r in rows:
            m[sigmas.index(r["sigma"]), phis.index(r["phi"])] = r[key]
        im = ax.imshow(m, vmin=50, vmax=100, cmap="viridis")
        for i in range(len(sigmas)):
            for j in range(len(phis)):
                if not np.isnan(m[i, j]):
                    ax.text(j, i, f"{m[i, j]:.0f}", ha="center", va="center", fontsize=7,
                            color="white" if m[i, j] < 75 else "black")
        ax.set_xticks(range(len(phis)), [f"{p:g}" for p in phis], fontsize=7)
        ax.set_yticks(range(len(sigmas)), [f"{s:g}" for s in sigmas], fontsize=7)
        ax.set_xlabel("phi", fontsize=8)
        ax.set_ylabel("sigma", fontsize=8)
        ax.set_title(title, fontsize=8)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="accuracy (%)")
    return fig
