"""``uanet-swarm plot mobility``: the replayed tracks on the grid, one panel per pattern.

The paper's Fig. 4 (four typical mobility patterns) drawn from the data: every track of
the shipped replay (or of ``--tracks``), in grid cells, row 0 at the top (north).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from uanet_swarm.config import MAX_SIZES

COLOURS = ("tab:blue", "tab:orange", "tab:red", "tab:green")
TITLES = ("(a) straight through", "(b) flies in, no landing", "(c) flies in and lands",
          "(d) takes off and flies out")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("mobility", help="replayed flight tracks coloured by pattern "
                                               "(Fig. 4 as data)")
    p.add_argument("--out", type=Path, default=Path("figures/fig4_mobility.png"),
                   help="PNG to write (default: figures/fig4_mobility.png, beside the other "
                        "figures)")
    p.add_argument("--tracks", type=Path, default=None,
                   help="a built .npz (default: the shipped Paris replay)")
    p.add_argument("--grid-size", type=int, default=32,
                   help=f"cells per side, 4..{MAX_SIZES['grid_size']} (as the env's grid_size)")
    p.set_defaults(func=_plot)


def _plot(args: argparse.Namespace) -> int:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from policies.figures import figure_path
    from uanet_swarm.mobility.replay import SHIPPED, ReplayTracks, to_cells

    if args.grid_size < 4:  # as EnvConfig.grid_size
        raise ValueError(f"--grid-size must be >= 4, got {args.grid_size}")
    if args.grid_size > MAX_SIZES["grid_size"]:
        raise ValueError(f"--grid-size must be <= {MAX_SIZES['grid_size']}, got {args.grid_size}")
    tracks = ReplayTracks.load(args.tracks or SHIPPED)  # a refused file makes no folder
    figure_path(args.out)
    g = args.grid_size
    cfg = tracks.config
    fig, axes = plt.subplots(2, 2, figsize=(9, 9), sharex=True, sharey=True)
    off = tracks.offset
    for p, ax in enumerate(axes.ravel()):
        ks = [k for k in range(tracks.length.size) if tracks.pattern[k] == p]
        for k in ks:
            cells = to_cells(tracks.uv[off[k]:off[k] + tracks.length[k]], g, 1)
            ls = "-" if tracks.split[k] == 0 else "--"
            ax.plot(cells[:, 1] + 0.5, cells[:, 0] + 0.5, ls, color=COLOURS[p], lw=0.8,
                    alpha=0.6)
            ax.plot(cells[-1, 1] + 0.5, cells[-1, 0] + 0.5, ".", color=COLOURS[p], ms=3)
        ap = np.clip(np.floor(tracks.airports * g), 0, g - 1) + 0.5  # the env's cells
        ax.plot(ap[:, 1], ap[:, 0], "k^", ms=8, label="airport")
        n_flights = len(set(tracks.flight[ks].tolist()))
        ax.set_title(f"{TITLES[p]}: {n_flights} tracks")
        ax.set_xlim(0, g)
        ax.set_ylim(g, 0)
        ax.set_aspect("equal")
        ax.grid(True, lw=0.3, alpha=0.5)
    axes[1, 0].set_xlabel("column (west to east)")
    axes[1, 1].set_xlabel("column (west to east)")
    axes[0, 0].set_ylabel("row (north at the top)")
    axes[1, 0].set_ylabel("row (north at the top)")
    axes[0, 0].legend(loc="lower left", fontsize=8)
    fig.suptitle(f"Replayed ADS-B tracks, {cfg.side_km:g} km around Paris-CDG on a {g}x{g} "
                 f"grid, {cfg.step_s:g} s per step (solid: train, dashed: test; dot: track "
                 "end)\nTrajectory data: The OpenSky Network, via the traffic library "
                 "(X. Olive), MIT licence", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0
