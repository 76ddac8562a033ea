"""Figure 2.10 for a probe: which dimensions of the switching variables s encode a hidden
quantity. Per continuous probe key one PNG: the correlation of every dimension of s (the
whole state without switching variables) with the quantity on the held-out steps, and one
held-out episode's quantity beside the best-correlated dimension (fitted to its scale).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from lssm_cli.evaluate.probes import ProbeData
from lssm_cli.extras import pyplot as _pyplot


def plot_probe_correlations(scores: dict, test: ProbeData, out_dir: str | Path) -> list[Path]:
    """One ``probe_{key}.png`` in ``out_dir`` (created) per regression probe of ``scores``
    (``score_probes``) on the held-out data ``test``; returns the paths written."""
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for key, entry in scores.items():
        if "correlation" not in entry:
            continue
        corr = entry["correlation"]
        part, best, dims = corr["part"], corr["best_dim"], np.asarray(corr["dims"])
        fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.2), gridspec_kw={"width_ratios": [1, 2]})
        left.bar(np.arange(len(dims)), dims, color=["tab:red" if i == best else "tab:gray" for i in range(len(dims))])
        left.set_xlabel(f"dimension of {part}", fontsize=8)
        left.set_ylabel(f"correlation with {key}", fontsize=8)
        left.set_ylim(-1, 1)
        # the held-out episode with the widest range of the quantity shows the encoding best
        y, ep = test.targets[key].astype(float), test.episodes
        episodes = np.unique(ep)
        show = episodes[int(np.argmax([np.ptp(y[ep == e]) for e in episodes]))]
        rows = ep == show
        feature = test.features[part][rows, best].astype(float)
        slope, icpt = np.polyfit(feature, y[rows], 1) if np.ptp(feature) > 0 else (0.0, y[rows].mean())
        right.plot(test.steps[rows], y[rows], color="black", lw=1.2, label=key)
        right.plot(test.steps[rows], slope * feature + icpt, color="tab:red", lw=1.0, label=f"{part}[{best}] (scaled)")
        right.set_xlabel("step", fontsize=8)
        right.legend(fontsize=7, loc="best")
        right.set_title(f"held-out episode {int(show)} (correlation over all held-out steps: {corr['best']:.2f})", fontsize=9)
        for ax in (left, right):
            ax.tick_params(labelsize=7)
        fig.tight_layout()
        path = out / f"probe_{re.sub(r'[^A-Za-z0-9_.-]', '_', key)}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths
