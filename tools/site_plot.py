"""Draw a site map: flow lines, single-lane roads, roles and truck starts."""

from __future__ import annotations

from pathlib import Path

from onboard.contract.site import Site

ROLE_STYLE = {
    "load": ("#d62728", "s", "excavator"),
    "dump": ("#8c564b", "D", "fill area"),
    "start": ("#1f77b4", "o", "start"),
    "junction": ("#7f7f7f", "o", "junction"),
}


def draw_site(site: Site, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    xy = {n.id: n.xy for n in site.nodes}
    xs = [p[0] for p in xy.values()]
    ys = [p[1] for p in xy.values()]
    span = max(max(xs) - min(xs), max(ys) - min(ys), 1.0)
    fig, ax = plt.subplots(figsize=(10, 6))
    for e in site.edges:
        (x0, y0), (x1, y1) = xy[e.a], xy[e.b]
        if e.single_lane:
            ax.plot([x0, x1], [y0, y1], color="#ff7f0e", lw=5, solid_capstyle="round", zorder=1)
        else:
            ax.plot([x0, x1], [y0, y1], color="#555555", lw=2.5, zorder=1)
            ax.plot([x0, x1], [y0, y1], color="white", lw=0.8, zorder=1)
        # one tick per map unit: the cells a truck steps through
        for k in range(1, e.length):
            t = k / e.length
            ax.plot(x0 + t * (x1 - x0), y0 + t * (y1 - y0), "|", color="#333333", ms=6, zorder=2)
        ax.annotate(
            f"{e.length}",
            ((x0 + x1) / 2, (y0 + y1) / 2),
            xytext=(0, 7),
            textcoords="offset points",
            ha="center",
            fontsize=9,
            color="#333333",
        )
    for n in site.nodes:
        color, marker, _ = ROLE_STYLE[n.role]
        ax.plot(*n.xy, marker=marker, color=color, ms=13, zorder=3, mec="black")
        ax.annotate(n.id, n.xy, xytext=(0, -20), textcoords="offset points", ha="center", fontsize=10)
        if n.role != "junction":
            ax.annotate(ROLE_STYLE[n.role][2], n.xy, xytext=(0, -31), textcoords="offset points", ha="center",
                        fontsize=7.5, color=color)
    for i, start in enumerate(site.starts):
        x, y = xy[start]
        ax.annotate(
            f"truck {i}",
            (x, y),
            xytext=(0, 16 + 12 * [s for s in site.starts[:i]].count(start)),
            textcoords="offset points",
            ha="center",
            fontsize=9,
            color="#1f77b4",
            fontweight="bold",
        )
    legend = [
        Line2D([], [], color="#ff7f0e", lw=5, label="single lane (no passing)"),
        Line2D([], [], color="#555555", lw=2.5, label="two-lane road"),
    ] + [
        Line2D([], [], color=c, marker=m, ls="", ms=10, mec="black", label=name)
        for c, m, name in ROLE_STYLE.values()
    ]
    ax.legend(handles=legend, loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=9)
    t = site.task
    ax.set_title(
        f"{site.name}: {site.n_trucks} trucks, {t.target_loads} loads, load {t.load_steps} / dump {t.dump_steps} steps"
        f"  (1 unit = {site.scale_m:g} m)"
    )
    ax.set_aspect("equal")
    pad = 0.12 * span
    ax.set_xlim(min(xs) - pad, max(xs) + pad)
    ax.set_ylim(min(ys) - pad, max(ys) + pad)
    ax.axis("off")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
