"""Figures: the convergence plot of a fit."""

from __future__ import annotations

from .files import atomic_path


def plot_fit(result, path, truth=None) -> None:
    """Loss and fitted coefficients against iteration (written atomically).

    ``result``: a :class:`jaxvpt.FitResult` or its JSON dict;
    ``truth``: optional dict of true values, drawn as dashed lines.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = result if isinstance(result, dict) else result.to_json()
    params = list(r["params"])
    fig, axes = plt.subplots(1, 1 + len(params), figsize=(4 * (1 + len(params)), 3.2))
    it = range(1, len(r["loss_history"]) + 1)
    axes[0].semilogy(it, r["loss_history"], "k.-")
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel("loss (0.5 sum r^2)")
    for ax, p in zip(axes[1:], params):
        ax.plot(it, [v[p] for v in r["value_history"]], ".-", label="iterate")
        est = r.get("estimate_history") or []
        if est and est != r["value_history"]:
            ax.plot(it, [v[p] for v in est], "-", color="C2", label="estimate (running average)")
        v, e = r["values"][p], r["total_stderr"][p]
        ax.axhspan(v - e, v + e, color="C1", alpha=0.3, label="fit +/- error")
        if truth and p in truth:
            ax.axhline(truth[p], color="k", ls="--", label="truth")
        ax.set_xlabel("iteration")
        ax.set_ylabel(p)
        ax.legend(fontsize=7)
    fig.suptitle(f"{r['solver']}: {r['iterations']} iterations, {r['timings']['total']:.1f} s, {r['result']}",
                 fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format=str(path).rsplit(".", 1)[-1])
    plt.close(fig)
