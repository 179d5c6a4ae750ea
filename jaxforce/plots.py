"""Figures (matplotlib, imported lazily so the core never needs a display)."""

from __future__ import annotations

import numpy as np

__all__ = [
    "configuration_runs",
    "feasibility_columns",
    "new_figure",
    "plot_curves",
    "plot_feasibility",
    "plot_grasps",
    "plot_grouped_bars",
    "plot_plan",
    "plot_top_view",
    "save_figure",
    "save_plan_figure",
]


def _box_faces(extents, pose):
    """The six faces ``(6, 4, 3)`` of a box ``extents (3,)`` at ``pose (4, 4)``."""
    s = np.asarray(extents, dtype=float) / 2
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * s
    corners = corners @ pose[:3, :3].T + pose[:3, 3]
    quads = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return corners[np.array(quads)]


def plot_grasps(
    obj, grasps, configuration=None, ax=None, *, gripper=None, max_grasps=300, approach_length=0.03
):
    """Draw an object, its grasps, and optionally one dual-arm configuration's two grippers.

    Args:
      obj: ``objects.Object`` (drawn in its own frame).
      grasps: ``grasps.Grasps``: contacts as dots, approach axes as short lines ending at the
        grasp centre (they point along the approach, from the palm side).
      configuration: ``(left, right)`` grasp indices whose grippers are drawn as boxes (left
        blue, right red), or ``None``.
      ax: a matplotlib 3D axis (default: a new figure's).
      gripper: ``grasps.Gripper`` for the boxes (default ``Gripper()``).
      max_grasps: draw at most this many grasps (evenly strided).
      approach_length: length of the approach lines [m].

    Returns:
      The axis.
    """
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from .grasps import Gripper

    gripper = gripper or Gripper()
    if ax is None:
        fig = plt.figure(figsize=(7, 6))
        ax = fig.add_subplot(projection="3d")
    mesh = obj.mesh
    ax.add_collection3d(
        Poly3DCollection(
            mesh.triangles,
            facecolor=(0.8, 0.65, 0.45, 0.35),
            edgecolor=(0.5, 0.4, 0.3, 0.3),
            linewidth=0.3,
        )
    )
    stride = max(1, int(np.ceil(len(grasps) / max_grasps)))
    idx = np.arange(0, len(grasps), stride)
    pts = grasps.points[idx].reshape(-1, 3)
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=4, c="k", depthshade=False, label="contacts")
    centre = grasps.poses[idx, :3, 3]
    start = centre - approach_length * grasps.poses[idx, :3, 2]
    for a, b in zip(start, centre):
        ax.plot(*np.stack([a, b]).T, color="tab:green", linewidth=0.7)
    if configuration is not None:
        for g, colour, name in zip(configuration, ("tab:blue", "tab:red"), ("left", "right")):
            g = int(g)
            faces = np.concatenate(
                [
                    _box_faces(e, grasps.poses[g] @ local)
                    for e, local in gripper.boxes(grasps.widths[g])
                ]
            )
            ax.add_collection3d(
                Poly3DCollection(
                    faces, facecolor=colour, alpha=0.35, edgecolor=colour, linewidth=0.5
                )
            )
            ax.plot(
                [], [], color=colour, linewidth=6, alpha=0.5, label=f"{name} gripper (grasp {g})"
            )
    lo, hi = mesh.bounds
    span = max(hi - lo) / 2 + 0.08
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - span, mid[0] + span)
    ax.set_ylim(mid[1] - span, mid[1] + span)
    ax.set_zlim(mid[2] - span, mid[2] + span)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(f"{obj.name}: {len(grasps)} grasps")
    ax.legend(loc="upper left", fontsize=8)
    return ax


# --------------------------------------------------------------------------------------------
# Plans, feasibility matrices and the experiments' figures. Figures are built on
# ``matplotlib.figure.Figure`` (no pyplot, no display backend), saved through Agg.


def new_figure(nrows=1, ncols=1, *, size=(6.4, 4.8), **subplot_kw):
    """A ``(Figure, axes)`` pair without pyplot (axes squeezed as ``plt.subplots`` does)."""
    import numpy as _np
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    axes = fig.subplots(nrows, ncols, **subplot_kw)
    return fig, axes if not isinstance(axes, _np.ndarray) else axes


def save_figure(fig, path, *, dpi=130):
    """Write ``fig`` as PNG to ``path`` (folders created); returns the path."""
    from pathlib import Path as _Path

    path = _Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def configuration_runs(configs):
    """Maximal runs of consecutive operations with the same configuration.

    Args:
      configs: ``(n_ops, d)`` int per-operation configurations (e.g. ``(pose, left, right)``).

    Returns:
      list of ``(configuration tuple, first op, last op)``.
    """
    import numpy as _np

    configs = _np.asarray(configs)
    runs, start = [], 0
    for i in range(1, len(configs) + 1):
        if i == len(configs) or not _np.array_equal(configs[i], configs[start]):
            runs.append((tuple(int(v) for v in configs[start]), start, i - 1))
            start = i
    return runs


def _span_label(first, last):
    return f"op {first}" if first == last else f"ops {first}-{last}"


def _outline_xy(mesh):
    """The object's silhouette seen from above (+z), as a closed ``(n, 2)`` polygon: the convex
    hull of the vertices (exact for boards, boxes and cylinders; a hull for other meshes)."""
    import numpy as _np
    from scipy.spatial import ConvexHull

    xy = _np.asarray(mesh.vertices)[:, :2]
    hull = ConvexHull(xy)
    ring = xy[hull.vertices]
    return _np.concatenate([ring, ring[:1]])


def plot_top_view(task, configs, grasps, *, ax, colors=None, arrow_scale=None, label_every=None):
    """The object seen from above (object frame), the operation forces and the grasps of each
    configuration of a sequence, coloured by the span of operations the configuration covers.

    Args:
      task: a ``tasks.Task`` (object and operations).
      configs: ``(n_ops, 3)`` int ``(pose, left, right)`` per operation.
      grasps: the ``grasps.Grasps`` the indices refer to.
      ax: a matplotlib Axes.
      colors: colours per run (default: the ``tab10`` cycle).
      arrow_scale: metres per newton of in-plane force (default: the largest in-plane force
        draws 12 % of the object's size).
      label_every: label every n-th operation (default: about 10 labels).

    Drilling and puncturing forces point into the face: they are drawn as circled crosses
    (their in-plane component, if any, as an arrow).
    """
    import numpy as _np
    from matplotlib.patches import Patch
    from matplotlib.lines import Line2D

    ops, mesh = task.operations, task.object.mesh
    runs = configuration_runs(configs)
    palette = colors or [f"C{i % 10}" for i in range(len(runs))]
    outline = _outline_xy(mesh)
    ax.fill(outline[:, 0], outline[:, 1], color="0.93", zorder=0)
    ax.plot(outline[:, 0], outline[:, 1], color="0.35", lw=1.2, zorder=1)
    size = float(_np.max(mesh.extents[:2]))
    planar = ops.forces[:, :2]
    planar_norm = _np.linalg.norm(planar, axis=1)
    scale = arrow_scale or (0.12 * size / max(float(planar_norm.max()), 1e-9))
    op_color = _np.empty(len(ops), dtype=object)
    for (cfg, first, last), color in zip(runs, palette):
        op_color[first : last + 1] = color
    every = label_every or max(1, len(ops) // 10)
    for i, (p, f) in enumerate(zip(ops.points, ops.forces)):
        vertical = abs(f[2]) > 0.7 * _np.linalg.norm(f)
        if planar_norm[i] > 1e-9 and not (vertical and planar_norm[i] < 0.3 * _np.linalg.norm(f)):
            ax.annotate(
                "",
                xy=(p[0] + scale * f[0], p[1] + scale * f[1]),
                xytext=(p[0], p[1]),
                arrowprops=dict(arrowstyle="->", color=op_color[i], lw=1.4),
                zorder=4,
            )
        if vertical:
            ax.plot(p[0], p[1], marker="o", ms=8, mfc="white", mec=op_color[i], mew=1.4, zorder=4)
            ax.plot(p[0], p[1], marker="x", ms=5, color=op_color[i], mew=1.4, zorder=5)
        else:
            ax.plot(p[0], p[1], ".", color=op_color[i], ms=4, zorder=4)
        if i % every == 0 or i == len(ops) - 1:
            ax.annotate(
                str(i),
                (p[0], p[1]),
                textcoords="offset points",
                xytext=(4, 4),
                fontsize=7,
                color="0.2",
            )
    # Earlier configurations are drawn wider, so a grasp kept across runs stays visible below.
    n = len(runs)
    for k, ((pose, left, right), first, last) in enumerate(runs):
        color = palette[k]
        width = 2.0 + 3.0 * (n - 1 - k) / max(n - 1, 1)
        for arm, g, style in (("L", left, "-"), ("R", right, "--")):
            pts = grasps.points[g]
            centre = grasps.poses[g, :3, 3]
            approach = grasps.poses[g, :3, 2]
            ax.plot(
                pts[:, 0], pts[:, 1], style, color=color, lw=width, solid_capstyle="round", zorder=6
            )
            # a pinch through a thin board projects to a point: mark the contacts themselves
            ax.plot(
                pts[:, 0].mean(),
                pts[:, 1].mean(),
                "o" if arm == "L" else "s",
                color=color,
                ms=3 + width,
                mec="k",
                mew=0.5,
                zorder=7,
            )
            # the palm sits behind the contacts, against the approach direction
            palm = centre - 0.05 * approach
            ax.plot(
                [centre[0], palm[0]],
                [centre[1], palm[1]],
                style,
                color=color,
                lw=max(1.0, width / 2),
                zorder=6,
            )
            ax.annotate(
                arm,
                (palm[0], palm[1]),
                fontsize=7,
                color=color,
                ha="center",
                va="center",
                zorder=7,
                bbox=dict(boxstyle="circle,pad=0.15", fc="white", ec=color, lw=0.8),
            )
    handles = [
        Patch(color=c, label=f"config {k + 1}: {_span_label(first, last)}")
        for k, ((_, first, last), c) in enumerate(zip(runs, palette))
    ]
    handles += [
        Line2D([], [], color="0.3", ls="-", label="left grasp"),
        Line2D([], [], color="0.3", ls="--", label="right grasp"),
    ]
    ax.legend(
        handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False
    )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (object frame)")
    ax.set_ylabel("y [m]")
    return ax


def feasibility_columns(stable, sequences, *, max_columns=24):
    """A readable subset of a feasibility tensor's configurations.

    Args:
      stable: bool ``(n_ops, n_poses, n_a, n_b)`` (or ``(n_ops, n_states)``).
      sequences: ``{name: (n_ops, 3) configs}`` whose configurations must be shown.
      max_columns: total columns; the rest are the configurations stable for the most
        operations (ties: the longest consecutive run).

    Returns:
      ``(columns (n_cols,) flat state indices, matrix (n_ops, n_cols) bool, paths {name: (n_ops,)
      column index per operation})``; columns are ordered by the first operation they cover.
    """
    import numpy as _np

    stable = _np.asarray(stable, dtype=bool)
    n_ops = stable.shape[0]
    shape = stable.shape[1:]
    flat = stable.reshape(n_ops, -1)
    needed = []
    for configs in sequences.values():
        for c in _np.asarray(configs):
            idx = int(_np.ravel_multi_index(tuple(int(v) for v in c), shape))
            if idx not in needed:
                needed.append(idx)
    coverage = flat.sum(axis=0)
    # longest run of consecutive stable operations per state
    run = _np.zeros(flat.shape[1], dtype=int)
    best = _np.zeros(flat.shape[1], dtype=int)
    for i in range(n_ops):
        run = _np.where(flat[i], run + 1, 0)
        best = _np.maximum(best, run)
    order = _np.lexsort((-best, -coverage))  # coverage first, then run length
    columns = list(needed)
    for idx in order:
        if len(columns) >= max(max_columns, len(needed)):
            break
        if coverage[idx] == 0:
            break
        if int(idx) not in columns:
            columns.append(int(idx))
    first = [int(_np.argmax(flat[:, c])) if flat[:, c].any() else n_ops for c in columns]
    columns = [c for _, c in sorted(zip(first, columns), key=lambda t: t[0])]
    lookup = {c: k for k, c in enumerate(columns)}
    paths = {}
    for name, configs in sequences.items():
        paths[name] = _np.array(
            [
                lookup[int(_np.ravel_multi_index(tuple(int(v) for v in c), shape))]
                for c in _np.asarray(configs)
            ]
        )
    return _np.array(columns, dtype=int), flat[:, columns], paths


def plot_feasibility(matrix, *, ax, column_labels=None, paths=None, margins=None, title=None):
    """An operations-by-configurations feasibility matrix with sequences drawn on it.

    Args:
      matrix: ``(n_ops, n_cols)`` bool (stable).
      ax: a matplotlib Axes.
      column_labels: ``n_cols`` strings.
      paths: ``{name: (n_ops,) column index per operation}``; the first is drawn as the main
        path (thick line), the others as offset markers.
      margins: optional ``(n_ops, n_cols)`` margins shown as shades of the stable cells.
    """
    import numpy as _np
    from matplotlib.colors import ListedColormap

    matrix = _np.asarray(matrix, dtype=bool)
    n_ops, n_cols = matrix.shape
    if margins is not None:
        shade = _np.where(matrix, _np.clip(_np.asarray(margins, dtype=float), 1.0, 3.0), _np.nan)
        im = ax.imshow(
            shade,
            cmap="Greens",
            vmin=0.5,
            vmax=3.0,
            aspect="auto",
            interpolation="nearest",
            origin="upper",
        )
        cbar = ax.figure.colorbar(im, ax=ax, shrink=0.8, pad=0.01)
        cbar.set_label("margin s* (stable cells, clipped to 3)", fontsize=7)
        cbar.ax.tick_params(labelsize=7)
    else:
        ax.imshow(
            matrix,
            cmap=ListedColormap(["white", "#7fc97f"]),
            vmin=0,
            vmax=1,
            aspect="auto",
            interpolation="nearest",
            origin="upper",
        )
    ax.set_xticks(_np.arange(n_cols + 1) - 0.5, minor=True)
    ax.set_yticks(_np.arange(n_ops + 1) - 0.5, minor=True)
    ax.grid(which="minor", color="0.85", lw=0.4)
    ax.tick_params(which="minor", length=0)
    styles = [
        dict(color="crimson", lw=2.2, marker="o", ms=4),
        dict(color="navy", ls="none", marker="s", ms=3.5),
        dict(color="darkorange", ls="none", marker="^", ms=3.5),
        dict(color="purple", ls="none", marker="D", ms=3),
    ]
    for k, (name, cols) in enumerate((paths or {}).items()):
        offset = 0.0 if k == 0 else (0.22 * (1 if k % 2 else -1))
        ax.plot(
            _np.asarray(cols) + offset,
            _np.arange(n_ops),
            label=name,
            zorder=3 + (k == 0),
            **styles[min(k, len(styles) - 1)],
        )
    if paths:
        ax.legend(fontsize=7, loc="lower right", framealpha=0.9)
    if column_labels is not None:
        ax.set_xticks(_np.arange(n_cols))
        ax.set_xticklabels(column_labels, rotation=90, fontsize=6)
    ax.set_yticks(_np.arange(n_ops))
    ax.set_yticklabels([str(i) for i in range(n_ops)], fontsize=6)
    ax.set_xlabel("configuration (pose:left,right)")
    ax.set_ylabel("operation")
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def _plan_stable_columns(task, plan):
    """Stability of the plan's own configurations against every operation, ``(n_ops, n_cfg)``
    bool and margins, for :func:`plot_plan` when no feasibility tensor is given. Reuses the IK
    cache of the planning run (same robot, poses and grasps)."""
    import numpy as _np

    from . import kinematics as K
    from .grasps import Configurations
    from .stability import configuration_margins

    states = sorted({tuple(int(v) for v in c) for c in plan.configurations})
    reach = K.reachability(
        task.load_robot(), plan.object_poses[: plan.n_task_poses], plan.grasps, progress=False
    )
    cfg = Configurations(*(_np.array(v) for v in zip(*states)))
    contacts = cfg.contact_set(task.gripper, plan.grasps, reach)
    result = configuration_margins(
        contacts,
        task.operations,
        task.object,
        reach.object_poses[cfg.pose_index, :3, :3],
        model=task.model,
        n_primitives=task.n_primitives,
        progress=False,
    )
    return states, result.stable, result.margin


def plot_plan(task, plan, stable=None, *, margin=None, sequences=None, ax=None, max_columns=24):
    """The two panels of a plan: the object from above with forces and grasps (coloured by the
    operations each configuration covers), and the feasibility matrix with the plan's path.

    Args:
      task: the ``tasks.Task`` that was planned.
      plan: its ``planner.Plan``.
      stable: optional bool ``(n_ops, n_poses, n_a, n_b)`` feasibility tensor of the plan; with
        it the matrix shows the plan's configurations and the top-covering ones; without it
        only the plan's own configurations (checked here against every operation).
      margin: optional margins, same shape as ``stable`` (shades the stable cells).
      sequences: optional ``{name: (n_ops, 3) configs}`` baselines drawn on the matrix too.
      ax: optional pair of Axes ``(top view, matrix)``; default a new figure.
      max_columns: configurations shown in the matrix.

    Returns:
      the matplotlib Figure.
    """
    import numpy as _np

    if ax is None:
        n_cols = (
            max_columns
            if stable is not None
            else len({tuple(c) for c in _np.asarray(plan.configurations).tolist()})
        )
        fig, ax = new_figure(
            1, 2, size=(13.0, 5.2), width_ratios=[1.15, max(0.6, min(1.4, 0.06 * n_cols))]
        )
    else:
        fig = ax[0].figure
    top, mat = ax
    configs = _np.asarray(plan.configurations)
    plot_top_view(task, configs, plan.grasps, ax=top)
    moves = f"{plan.gripper_moves} gripper move" + ("" if plan.gripper_moves == 1 else "s")
    top.set_title(f"{task.name}: {moves}, smallest margin {plan.min_margin:.2f}", fontsize=9)
    seqs = {"DP plan": configs}
    for name, c in (sequences or {}).items():
        seqs[name] = _np.asarray(c)
    if stable is not None:
        columns, matrix, paths = feasibility_columns(stable, seqs, max_columns=max_columns)
        shape = _np.asarray(stable).shape[1:]
        states = [tuple(int(v) for v in _np.unravel_index(c, shape)) for c in columns]
        shade = None
        if margin is not None:
            shade = _np.asarray(margin).reshape(len(configs), -1)[:, columns]
        n_total = int(_np.asarray(stable).reshape(len(configs), -1).any(axis=0).sum())
        title = (
            f"feasibility: {len(columns)} shown of the {n_total} configurations stable "
            "for some operation"
        )
    else:
        states, matrix, shade = _plan_stable_columns(task, plan)
        lookup = {s: k for k, s in enumerate(states)}
        paths = {"DP plan": _np.array([lookup[tuple(int(v) for v in c)] for c in configs])}
        title = "feasibility of the plan's configurations"
    labels = [f"{p}:{a},{b}" for p, a, b in states]
    plot_feasibility(matrix, ax=mat, column_labels=labels, paths=paths, margins=shade, title=title)
    return fig


def save_plan_figure(task, plan, path, stable=None, **kwargs):
    """Write :func:`plot_plan`'s figure to ``path`` (PNG); returns the path."""
    return save_figure(plot_plan(task, plan, stable, **kwargs), path)


def plot_grouped_bars(
    groups, series, *, ax, ylabel=None, annotate=True, reference=None, fmt="{:g}"
):
    """Grouped bars: ``groups`` labels along x, one bar per series in each group.

    Args:
      groups: ``n_groups`` labels.
      series: ``{name: (n_groups,) values}`` (NaN: no bar).
      ax: a matplotlib Axes.
      reference: optional ``{name: (n_groups,) values}`` drawn as black ticks over the groups
        (e.g. published numbers); None values are skipped.
    """
    import numpy as _np

    n = len(series)
    width = 0.8 / max(n, 1)
    x = _np.arange(len(groups))
    for k, (name, values) in enumerate(series.items()):
        values = _np.asarray(values, dtype=float)
        pos = x - 0.4 + width * (k + 0.5)
        bars = ax.bar(pos, _np.nan_to_num(values), width, label=name, color=f"C{k}")
        if annotate:
            for b, v in zip(bars, values):
                if _np.isfinite(v):
                    ax.annotate(
                        fmt.format(v),
                        (b.get_x() + b.get_width() / 2, b.get_height()),
                        textcoords="offset points",
                        xytext=(0, 2),
                        ha="center",
                        fontsize=7,
                    )
    for k, (name, values) in enumerate((reference or {}).items()):
        for xi, v in zip(x, values):
            if v is not None:
                ax.plot(
                    [xi - 0.42, xi + 0.42],
                    [v, v],
                    color="k",
                    ls=":" if k else "--",
                    lw=1.3,
                    label=name
                    if xi == x[[i for i, w in enumerate(values) if w is not None][0]]
                    else None,
                )
    ax.set_xticks(x)
    ax.set_xticklabels(groups)
    if ylabel:
        ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    return ax


def plot_curves(x, curves, *, ax, xlabel=None, ylabel=None, logx=False, logy=False, markers=True):
    """Line plots ``{label: y (len(x),)}`` (or ``{label: (x, y)}``) on one Axes."""
    import numpy as _np

    for k, (name, y) in enumerate(curves.items()):
        xs, ys = y if isinstance(y, tuple) else (x, y)
        ax.plot(
            _np.asarray(xs, dtype=float),
            _np.asarray(ys, dtype=float),
            marker="o" if markers else None,
            ms=4,
            label=name,
        )
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    if xlabel:
        ax.set_xlabel(xlabel)
    if ylabel:
        ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return ax
