"""Figures of a campaign (the reference study's set) from the stored runs and the scaling
analysis.  Each legend names the parameter that colour, marker or line style encodes.
Flagged runs (non-empty ``table["flags"]``) are drawn open (markers) or faded with an open
end marker (curves), labelled "flagged"; unconverged runs that the analysis kept
(``--include-unconverged``) carry a cross (markers) or are dashed (curves), labelled "not
converged"; runs without a drawable value (NaN, or <= 0 on a log axis) are counted over the
panel.  A figure whose data are missing is skipped."""

from __future__ import annotations

import functools
import itertools
import math
from pathlib import Path

# The object-oriented interface, not pyplot: figures go to files, so no backend and no
# global figure registry are involved (and a notebook's backend is left alone).
import matplotlib
import numpy as np
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection, PatchCollection, PathCollection
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle
from matplotlib.ticker import FuncFormatter, NullFormatter

from jaxcompact.measure import force_pdf
from jaxcompact.scaling import master_curve_e_r

LABELS = {
    "void_ratio": "void ratio $e$", "packing_fraction": r"packing fraction $\phi$",
    "Z": "coordination $Z$", "Z_plus": "compressive coordination $Z^+$",
    "Z_minus": "tensile coordination $Z^-$", "Zm_over_Z": "tensile share $Z^-/Z$",
    "beta_plus": r"compressive tail exponent $\beta^+$",
    "beta_minus": r"tensile tail exponent $\beta^-$", "eta": r"$\eta = \sigma_c/p$",
    "eta_star": r"$\eta^* = \sigma_c/\sqrt{p\,\sigma_e}$", "a_eta_star": r"$\alpha_n\,\eta^*$",
    "a14_eta_star": r"$\alpha_n^{1/4}\,\eta^*$", "am14_eta_star": r"$\alpha_n^{-1/4}\,\eta^*$",
    "e_r": "reduced void ratio\n" r"$e_r = (e - e_{\min})/(e_{\max} - e_{\min})$",
    "phi_r": "reduced packing fraction\n"
             r"$\phi_r = (\phi - \phi_{\min})/(\phi_{\max} - \phi_{\min})$",
    "s": "$s = (1 - e_r)/e_r$", "x": r"$x = \eta\,(p/\sigma_e)^{\gamma}$ (fitted $\gamma$)",
    "sigma_c": r"$\sigma_c$ [MPa]", "pressure": "$p$ [MPa]",
    "sigma_e": r"$\sigma_e$ [MPa]", "p_crit": r"$p_c = \sigma_c^2/\sigma_e$ [MPa]",
}
LOG = {"eta", "eta_star", "x", "a_eta_star", "a14_eta_star", "am14_eta_star", "sigma_c",
       "pressure", "sigma_e", "s", "p_crit"}
PARAMS = {"sigma_c": (r"\sigma_c", " MPa"), "pressure": ("p", " MPa"),
          "sigma_e": (r"\sigma_e", " MPa"), "alpha_n": (r"\alpha_n", ""),
          "wall_mass_ratio": ("m_w/m", ""), "initial_void_ratio": ("e_i", "")}
MARKERS, STYLES, GREY = "osD^vP*Xph", ["-", "--", ":", "-."], "0.45"
FLAG_MARKER = ("flagged (open)", {"ls": "", "marker": "o", "mfc": "none", "mec": "k"})
FLAG_CURVE = ("flagged (faded, open end)",
              {"color": GREY, "alpha": 0.5, "marker": "o", "mfc": "none"})
#: Unconverged runs kept in the analysis (--include-unconverged): still compacting at the cap.
UNCONVERGED_MARKER = ("not converged (cross), kept by --include-unconverged",
                      {"ls": "", "marker": "x", "color": "k"})
UNCONVERGED_CURVE = ("not converged (dashed), kept by --include-unconverged",
                     {"color": GREY, "ls": "--"})


class _Skip(Exception):
    """The figure's data are missing; the message says what is missing."""


def _g(v) -> str:
    """A number for mathtext: 3 significant digits, powers of ten outside [1e-3, 1e3)."""
    v = float(v)
    if not math.isfinite(v) or v == 0 or (abs(v) >= 1e-3 and "e" not in f"{v:.3g}"):
        return f"{v:.3g}"
    mant, exp = f"{v:.2e}".split("e")
    mant = mant.rstrip("0").rstrip(".")
    return ("" if mant == "1" else mant + r"\times") + f"10^{{{int(exp)}}}"


def _param(key: str, value) -> str:
    return f"${PARAMS[key][0]} = {_g(value)}${PARAMS[key][1]}"


def _spread(values, k: int) -> np.ndarray:
    """Up to k entries spread evenly over values (in their order)."""
    values = np.asarray(values)
    return values if len(values) <= k else values[
        np.unique(np.round(np.linspace(0, len(values) - 1, k)).astype(int))]


def _levels(values) -> np.ndarray:
    return np.unique(values[np.isfinite(values)] if values.dtype.kind == "f" else values)


def _middle(values):
    levels = _levels(values)
    return levels[(len(levels) - 1) // 2] if len(levels) else math.nan


def _palette(levels, name="viridis") -> dict:
    cmap = matplotlib.colormaps[name]
    return {v: cmap(0.88 * k / max(len(levels) - 1, 1)) for k, v in enumerate(levels)}


def _style_axes(ax, xlabel, ylabel, logx=False, logy=False):
    ax.set(xscale="log" if logx else "linear", yscale="log" if logy else "linear",
           xlabel=xlabel, ylabel=ylabel)
    ax.grid(alpha=0.25)


def _tidy_log_axes(fig):
    """Log axes spanning under two decades label 2 and 5 between the decades, and then the
    decades in the same plain style (0.1, 0.2, 0.5, 1), not 10^-1 beside 0.2."""
    for ax in fig.axes:
        for axis, lim in ((ax.xaxis, ax.get_xlim()), (ax.yaxis, ax.get_ylim())):
            if axis.get_scale() == "log" and min(lim) > 0:
                if abs(math.log10(lim[1] / lim[0])) >= 2:
                    axis.set_minor_formatter(NullFormatter())
                    continue
                axis.set_major_formatter(FuncFormatter(lambda v, _: f"${_g(v)}$"))
                axis.set_minor_formatter(FuncFormatter(
                    lambda v, _: f"${_g(v)}$" if f"{v:.1e}"[:3] in ("2.0", "5.0") else ""))


def _pad_edges(fig, inner=0.04):
    """Move a limit out where a marker drawn inside it sits closer than `inner` (a fraction
    of the span, in the axis's own scale) to that edge, so no point is half hidden by the
    frame.  Points outside the limits were cut on purpose and stay cut; curves without
    markers may run to the edge."""
    for ax in fig.axes:
        points = [c.get_offsets() for c in ax.collections if isinstance(c, PathCollection)]
        points += [np.column_stack(line.get_data()) for line in ax.get_lines()
                   if line.get_marker() not in (None, "", " ", "None")]
        points = [np.asarray(p, float).reshape(-1, 2) for p in points if np.size(p)]
        if not points or ax.get_aspect() != "auto":
            continue
        xy = np.concatenate(points)
        for k, (get, put, scale) in enumerate(((ax.get_xlim, ax.set_xlim, ax.get_xscale()),
                                               (ax.get_ylim, ax.set_ylim, ax.get_yscale()))):
            lo, hi = sorted(get())
            fwd = np.log10 if scale == "log" else (lambda v: v)
            back = (lambda v: 10.0 ** v) if scale == "log" else (lambda v: v)
            v = xy[:, k]
            v = v[np.isfinite(v) & (v >= lo) & (v <= hi) & ((v > 0) if scale == "log" else True)]
            if not len(v) or not (lo > 0 or scale != "log"):
                continue
            a, b, vmin, vmax = fwd(lo), fwd(hi), fwd(v.min()), fwd(v.max())
            span = b - a
            if span <= 0:
                continue
            new_a = min(a, vmin - inner * span) if vmin - a < inner * span else a
            new_b = max(b, vmax + inner * span) if b - vmax < inner * span else b
            if (new_a, new_b) != (a, b):
                inverted = get()[0] > get()[1]
                limits = (back(new_a), back(new_b))
                put(limits[::-1] if inverted else limits)


def _handles(entries, flagged=None):
    """Legend handles: entries (label, Line2D keywords), then the `flagged` entries."""
    return [Line2D([], [], label=label, **kw) for label, kw in entries + list(flagged or [])]


def _cross_unconverged(ax, ctx, rows, xv, yv) -> None:
    """A cross over each kept unconverged run among rows (finite values only)."""
    r = rows & ctx.unconverged & np.isfinite(xv) & np.isfinite(yv)
    if np.any(r):
        ax.scatter(xv[r], yv[r], s=14, marker="x", color="k", linewidths=0.8, zorder=4)


def _legend(fig, entries, title, flagged=None):
    """A legend right of the panels."""
    fig.legend(handles=_handles(entries, flagged), loc="outside right upper", title=title,
               fontsize=8, title_fontsize=8, frameon=False)


class _Ctx:
    """The run table (with derived columns), the runs, and shared drawing helpers."""

    def __init__(self, runs, analysis):
        self.runs, self.an, self.notes = runs, analysis, []
        table = getattr(analysis, "table", None)
        if not table or not len(table.get("run_id", ())):
            raise _Skip("the analysis has no run table")
        t = {k: np.asarray(v) for k, v in table.items()}
        self.n = n = len(t["run_id"])
        for key in ("e_r", "s", "phi_r", "x"):
            t.setdefault(key, np.full(n, math.nan))
        t.setdefault("flags", np.full(n, "", dtype=object))
        t["used"] = np.asarray(t.get("used", t["flags"] == ""), bool)
        converged = np.asarray(t.get("converged", np.ones(n, bool)), bool)
        self.unconverged = t["used"] & ~converged
        with np.errstate(divide="ignore", invalid="ignore"):
            t["Zm_over_Z"] = t["Z_minus"] / t["Z"]
            for key, power in (("a_eta_star", 1), ("a14_eta_star", 0.25), ("am14_eta_star", -0.25)):
                t[key] = t["alpha_n"] ** power * t["eta_star"]
        self.t, self.main = t, t["family"] == "main"

    def run(self, i) -> dict:
        return self.runs.get(str(self.t["run_id"][i]), {})

    def having(self, part: str, *keys: str) -> np.ndarray:
        """Rows whose run stores a non-empty run[part][key] for every key."""
        def ok(i):
            data = self.run(i).get(part) or {}
            return all(k in data and np.size(data[k]) > 0 for k in keys)
        return np.asarray([ok(i) for i in range(self.n)], bool)

    def flag(self, rows, kind):
        """The legend's "flagged" entry and its "not converged" one, where rows hold any."""
        out = [kind] if np.any(rows & ~self.t["used"]) else []
        if np.any(rows & self.unconverged):
            out.append(UNCONVERGED_MARKER if kind is FLAG_MARKER else UNCONVERGED_CURVE)
        return out

    def figure(self, rows=1, cols=1, w=4.6, h=3.6, extra=1.6):
        fig = Figure(figsize=(w * cols + extra, h * rows), layout="constrained")
        return fig, fig.subplots(rows, cols, squeeze=False).ravel()

    def curve(self, ax, i, x, y, **kw):
        if self.unconverged[i]:
            kw = {"ls": "--", **kw}
        line, = ax.plot(x, y, lw=1.3, alpha=1.0 if self.t["used"][i] else 0.5, **kw)
        if not self.t["used"][i] and len(x):
            ax.plot(x[-1:], y[-1:], "o", mfc="none", mec=line.get_color(), ms=6)

    def by_eta_star(self, rows, k, prefer_main=True) -> np.ndarray:
        """Up to k of rows spread over eta* (the main family's rows first if prefer_main)."""
        rows = rows & np.isfinite(self.t["eta_star"]) & (self.t["eta_star"] > 0)
        if prefer_main and np.any(rows & self.main):
            rows = rows & self.main
        idx = np.flatnonzero(rows)
        return _spread(idx[np.argsort(self.t["eta_star"][idx], kind="stable")], k)

    def eta_star_colours(self, fig, axes, idx):
        es = self.t["eta_star"][idx]
        norm = LogNorm(es.min(), es.max() if es.max() > es.min() else es.min() * 10)
        cmap = matplotlib.colormaps["viridis"]
        fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=list(axes),
                     label=LABELS["eta_star"], shrink=0.9)
        return lambda i: cmap(norm(self.t["eta_star"][i]))


# --- scatter figures: y vs x, colour = one parameter, marker = another -----------------
def _scatter(ax, ctx, sel, x, y, colour, marker, colours, markers) -> int:
    t = ctx.t
    xv, yv = t[x].astype(float), t[y].astype(float)
    ok = sel & np.isfinite(xv) & np.isfinite(yv)
    ok &= ((xv > 0) if x in LOG else True) & ((yv > 0) if y in LOG else True)
    for (cval, col), (mval, mk) in itertools.product(colours.items(), markers.items()):
        r = ok & (t[colour] == cval) & ((t[marker] == mval) if marker else True)
        if np.any(r):
            ax.scatter(xv[r], yv[r], s=30, marker=mk, zorder=3, linewidths=1.1, edgecolors=[col],
                       facecolors=[col if u else "none" for u in t["used"][r]])
    _cross_unconverged(ax, ctx, ok, xv, yv)
    if missing := int(np.sum(sel) - np.sum(ok)):
        ax.set_title(f"{missing} run(s) without a drawable value not shown", fontsize=7,
                     color=GREY, loc="right")
    _style_axes(ax, LABELS[x], LABELS[y], x in LOG, y in LOG)
    return int(np.sum(ok))


def _scatter_figure(ctx, panels, select, colour, marker, title, overlay):
    t = ctx.t
    sel, subtitle = select(ctx)
    if not np.any(sel):
        raise _Skip(subtitle)
    colours = _palette(_levels(t[colour][sel]))
    markers = ({v: MARKERS[k % len(MARKERS)] for k, v in enumerate(_levels(t[marker][sel]))}
               if marker else {None: "o"})
    fig, axes = ctx.figure((len(panels) + 1) // 2, 2 if len(panels) > 1 else 1)
    if sum(_scatter(ax, ctx, sel, x, y, colour, marker, colours, markers)
           for ax, (x, y) in zip(axes, panels, strict=False)) == 0:
        ys = ", ".join(dict.fromkeys(y for _, y in panels))
        relative = {"e_r", "s", "phi_r"} & set(ys.split(", "))
        law = getattr(ctx.an, "e_max_fit", None) or not relative
        unpinned = getattr(ctx.an, "undetermined", {}) if relative else {}
        why = ("" if law else " (no e_max law)") + (
            f" ({' and '.join(unpinned)} not determined by the data)" if unpinned else "")
        raise _Skip(f"no run has a drawable {ys}{why}")
    if overlay is not None:
        overlay(ctx, axes)
    # Legend markers are drawn as the points are: open when no selected run is usable.
    face = {} if np.any(sel & t["used"]) else {"mfc": "none"}
    entries = [(_param(colour, v), {"ls": "", "marker": "o", "color": c, **face})
               for v, c in colours.items()]
    entries += [(_param(marker, v), {"ls": "", "marker": m, "color": GREY, **face})
                for v, m in markers.items() if marker]
    _legend(fig, entries, f"colour: ${PARAMS[colour][0]}$"
            + (f", marker: ${PARAMS[marker][0]}$" if marker else ""), ctx.flag(sel, FLAG_MARKER))
    fig.suptitle(": ".join(filter(None, [title, subtitle])), fontsize=10)
    return fig


def _sel_main(ctx, key=None):
    """The main family, at the middle value of `key` if given."""
    if not np.any(ctx.main) or key is None:
        return ctx.main, "main family" if np.any(ctx.main) else "no main-family runs"
    v = _middle(ctx.t[key][ctx.main])
    return ctx.main & np.isclose(ctx.t[key], v), f"main family, {_param(key, v)}"


def _sel_damping(ctx):
    t = ctx.t
    damp = t["family"] == "damping"
    pairs = set(zip(t["pressure"][damp], t["sigma_e"][damp], strict=True))
    at = np.asarray([pe in pairs for pe in zip(t["pressure"], t["sigma_e"], strict=True)], bool)
    sel = damp | (ctx.main & at)
    if len(_levels(t["alpha_n"][sel])) < 2:
        return sel & False, "the file has no runs with several alpha_n"
    return sel, r"damping family with the main runs at its $p$, $\sigma_e$"


def _master(ctx, axes, stem):
    """The joint fit's master curve over the first panel.  Against the fitted collapse
    variable x (stems *_vs_x) it is one curve: e_r (with phi_r per pressure on the second
    panel), or s with its two power laws and the crossover (where the laws have not merged).
    Against eta* it is one curve only when gamma = 1/2, so it is drawn at the campaign's
    lowest and highest p/sigma_e: the gap between the two is what gamma != 1/2 means."""
    if (m := getattr(ctx.an, "master", None)) is None:
        return ctx.notes.append(f"{stem}: drawn without the master curve (no fit)")
    v, ax = {**m.values, **m.curve()}, axes[0]
    (lo, hi), (ylo, yhi) = ax.get_xlim(), ax.get_ylim()
    grid = np.geomspace(lo, hi, 200)
    gamma = v.get("gamma", 0.5)
    if stem.endswith("_vs_eta_star"):
        t = ctx.t
        ratio = (t["pressure"] / t["sigma_e"])[ctx.main]
        ends = np.unique([np.nanmin(ratio), np.nanmax(ratio)])
        for r, ls in zip(ends, ("-", "--"), strict=False):
            e_r = master_curve_e_r(v, grid * r ** (gamma - 0.5))  # x = eta* (p/sigma_e)^(g-1/2)
            y = e_r if stem == "e_r_vs_eta_star" else (1 - e_r) / e_r
            ax.plot(grid, y, "k", ls=ls, lw=1.1, label=(
                rf"joint fit, $\gamma = {gamma:.3g}$, $p/\sigma_e = {_g(r)}$"))
        if stem == "s_vs_eta_star":
            ax.set_ylim(ylo, yhi)
    elif stem == "e_r_vs_x":
        e_r = master_curve_e_r(v, grid)
        ax.plot(grid, e_r, "k-", lw=1.2, label=rf"joint fit, $\gamma = {gamma:.3g}$")
        if len(axes) > 1 and (law := getattr(ctx.an, "e_max_fit", None)) is not None:
            # phi_r of the same curve depends on p through e_max(p): one line per pressure.
            e_min = law.e_min
            colours = _palette(_levels(ctx.t["pressure"][ctx.main]))
            for p, c in colours.items():
                e_max = float(law.e_max(p))
                phi = 1 / (1 + e_min + e_r * (e_max - e_min))
                lo_phi, hi_phi = 1 / (1 + e_max), 1 / (1 + e_min)
                axes[1].plot(grid, (phi - lo_phi) / (hi_phi - lo_phi), "-", color=c, lw=0.9)
            axes[1].set_xlim(lo, hi)
            axes[1].plot([], [], "k-", lw=0.9, label="joint fit at each $p$")
            axes[1].legend(fontsize=7, loc="best")
    elif m.merged:  # one law: splitting it into two would draw an arbitrary split
        ax.plot(grid, 1 / (v["a"] * grid ** v["alpha"]), "k-", lw=1.2, label=(
            rf"$s = 1/(c\,x^{{\alpha}})$, $c = {_g(v['a'])}$, $\alpha = {v['alpha']:.3g}$"))
        ax.set_ylim(ylo, yhi)
        ax.plot([], [], " ", label="no crossover: the two laws merged")
    else:
        a_law, b_law = v["a"] * grid ** v["alpha"], v["b"] * grid ** v["beta"]
        ax.plot(grid, 1 / (a_law + b_law), "k-", lw=1.2, label=(
            rf"joint fit $1/s = a\,x^{{\alpha}} + b\,x^{{\beta}}$, $\gamma = {gamma:.3g}$"))
        ax.plot(grid, 1 / a_law, "k--", lw=0.8,
                label=rf"$s = 1/(a\,x^{{\alpha}})$, $\alpha = {v['alpha']:.3g}$")
        ax.plot(grid, 1 / b_law, "k:", lw=1.0,
                label=rf"$s = 1/(b\,x^{{\beta}})$, $\beta = {v['beta']:.3g}$")
        # derived() gives a finite crossover whenever the laws have not merged.
        ax.plot([v["eta_star_m"]], [v["s_m"]], "r*", ms=12, zorder=4, label=(
            rf"crossover $(x_m, s_m) = ({_g(v['eta_star_m'])}, {_g(v['s_m'])})$"))
        ax.set_ylim(min(ylo, v["s_m"] / 2), max(yhi, v["s_m"] * 2))
    ax.set_xlim(lo, hi)
    ax.legend(fontsize=7, loc="best")


# --- curve figures ---------------------------------------------------------------------
def _series_figure(ctx, rows, keys, colour_key, colours, line_of, lines, line_name, title):
    """keys(t) of rows: colour = colour_key's value, line style = lines[line_of(i)][0]."""
    t = ctx.t
    fig, axes = ctx.figure(1, len(keys), w=4.6 if len(keys) > 1 else 5.6)
    for i in np.flatnonzero(rows):
        s = ctx.run(i)["series"]
        for ax, key in zip(axes, keys, strict=True):
            if key in s:
                ctx.curve(ax, i, 1e3 * s["time"], s[key], color=colours[t[colour_key][i]],
                          ls=lines[line_of(i)][0])
    for ax, key in zip(axes, keys, strict=True):
        _style_axes(ax, "time $t$ [ms]", LABELS[key])
    _legend(fig, [(_param(colour_key, v), {"color": c}) for v, c in colours.items()]
            + [(label, {"color": "k", "ls": ls}) for ls, label in lines.values()],
            f"colour: ${PARAMS[colour_key][0]}$, line: {line_name}", ctx.flag(rows, FLAG_CURVE))
    fig.suptitle(title, fontsize=10)
    return fig


def fig_series_e_Z(ctx):
    t = ctx.t
    sel = ctx.main & ctx.having("series", "time", "void_ratio")
    if not np.any(sel):
        raise _Skip("no main-family run has a time series")
    sel &= np.isclose(t["sigma_e"], se := _middle(t["sigma_e"][sel]))
    colours = _palette(_spread(_levels(t["sigma_c"][sel]), 4), "plasma")
    lines = {v: (STYLES[k], _param("pressure", v))
             for k, v in enumerate(_spread(_levels(t["pressure"][sel]), 3))}
    rows = sel & np.isin(t["sigma_c"], list(colours)) & np.isin(t["pressure"], list(lines))
    return _series_figure(ctx, rows, ("void_ratio", "Z"), "sigma_c", colours,
                          lambda i: t["pressure"][i], lines, "$p$",
                          f"Compaction histories, main family, {_param('sigma_e', se)}")


def _family_series(ctx, family):
    t, key = ctx.t, {"wall_mass": "wall_mass_ratio", "initial_void": "initial_void_ratio"}[family]
    has = ctx.having("series", "time", "void_ratio")
    fam, name = (t["family"] == family) & has, family.replace("_", "-")
    if not np.any(fam):
        raise _Skip(f"the file has no {name}-family runs with a time series")
    trip = list(zip(t["sigma_c"], t["pressure"], t["sigma_e"], strict=True))
    triples = sorted({trip[i] for i in np.flatnonzero(fam)})
    rows = has & (fam | (ctx.main & np.asarray([tr in triples for tr in trip], bool)))
    lines = {tr: (STYLES[k % 4], f"{_param('sigma_c', tr[0])}, {_param('pressure', tr[1])}")
             for k, tr in enumerate(triples)}
    return _series_figure(ctx, rows, ("void_ratio",), key,
                          _palette(_levels(t[key][rows])), lambda i: trip[i], lines,
                          r"($\sigma_c$, $p$)", f"{name} family with the matching main runs")


def fig_profiles(ctx):
    idx = ctx.by_eta_star(ctx.having("profile", "r_over_L", "void_ratio"), 8)
    if not len(idx):
        raise _Skip("no run has a void-ratio profile")
    fig, (ax,) = ctx.figure(1, 1, w=5.2)
    colour, values = ctx.eta_star_colours(fig, [ax], idx), []
    for i in idx:
        pr = ctx.run(i)["profile"]
        ctx.curve(ax, i, pr["r_over_L"], pr["void_ratio"], color=colour(i))
        values.append(pr["void_ratio"][np.isfinite(pr["void_ratio"])])
    values = np.concatenate(values)
    if np.any(values > (top := 1.3 * np.percentile(values, 90))):  # a small cube: huge e
        ax.set_ylim(0, top)
        ax.set_title(f"{int(np.sum(values > top))} point(s) above {top:.2f} cut off",
                     fontsize=7, color=GREY, loc="right")
    _style_axes(ax, "$r/L$ (cube of side $2r$ centred in the box)",
                "void ratio $e$ inside the cube")
    _legend(fig, [], r"colour: $\eta^*$", ctx.flag(np.isin(np.arange(ctx.n), idx), FLAG_CURVE))
    fig.suptitle("Void-ratio profiles", fontsize=10)
    return fig


def fig_e_max_vs_p(ctx):
    pts, law = getattr(ctx.an, "e_max_points", None), getattr(ctx.an, "e_max_fit", None)
    if not pts or not len(pts.get("pressure", ())):
        raise _Skip("no e_max law (the joint model was not fitted)")
    p, e, lo, hi = (np.asarray(pts[k], float) for k in ("pressure", "e_max", "ci_low", "ci_high"))
    fig, (ax, ax2) = ctx.figure(1, 2, w=5.0, extra=0.4)
    level = getattr(ctx.an, "settings", {}).get("level", 0.9)
    ax.errorbar(p, e, yerr=np.nan_to_num([e - lo, hi - e]), fmt="o", capsize=3,
                label=rf"joint fit $e_{{\max}}(p)$, {100 * level:g} % interval")
    # The runs at eta >= 1 against p_crit: with e_max set by p alone, each pressure's
    # high-cohesion points approach its own horizontal line whatever sigma_c^2/sigma_e is.
    t = ctx.t
    cand = ctx.main & (t["eta"] >= 1.0)
    colours = _palette(_levels(t["pressure"][cand]))
    for pv, col in colours.items():
        r = cand & (t["pressure"] == pv)
        ax2.scatter(t["p_crit"][r], t["void_ratio"][r], s=28, edgecolors=[col], zorder=3,
                    facecolors=[col if u else "none" for u in t["used"][r]])
        if law is not None:
            ax2.axhline(float(law.e_max(pv)), color=col, lw=1, ls="-")
    _cross_unconverged(ax2, ctx, cand, t["p_crit"].astype(float), t["void_ratio"].astype(float))
    _style_axes(ax2, LABELS["p_crit"], "void ratio $e$ (runs with $\\eta \\geq 1$)", logx=True)
    # Handles of their own: a scatter's label would copy the style of its first run.
    face = {} if np.any(cand & t["used"]) else {"mfc": "none"}
    entries = [(_param("pressure", pv), {"ls": "", "marker": "o", "color": col, **face})
               for pv, col in colours.items()]
    ax2.legend(handles=_handles(entries, ctx.flag(cand, FLAG_MARKER)), fontsize=7,
               title="colour: $p$; lines: law", title_fontsize=7)
    if law is not None:
        x = np.geomspace(p.min() / 2, p.max() * 2, 200)
        ax.plot(x, law.e_max(x), "k-", lw=1.2, label=(
            r"$e_{\max} = e_{\min} + \Delta e/[1 + C\,\Delta e\,\ln(p/p_\Delta)]$" "\n"
            rf"$\Delta e$ = {law.delta_e:.3g}, $C$ = {law.C:.3g}, "
            rf"$p_\Delta = {_g(law.p_ref_mpa)}$ MPa"))
        if "e_min" not in getattr(ctx.an, "undetermined", {}):
            ax.axhline(law.e_min, color=GREY, ls="--", lw=1,
                       label=rf"$e_{{\min}}$ = {law.e_min:.3g}")
    else:
        ctx.notes.append("e_max_vs_p: drawn without the e_max law (no fit)")
    _style_axes(ax, LABELS["pressure"], r"loosest void ratio $e_{\max}$", logx=True)
    ax.legend(fontsize=8)
    fig.suptitle("Loosest packing (plateau of $e$ at high cohesion)", fontsize=10)
    return fig


def fig_force_pdf(ctx):
    t = ctx.t
    ok = ctx.having("final", "contacts") & (np.isfinite(t["beta_plus"])
                                            | np.isfinite(t["beta_minus"]))
    # Every run with stored contacts, whatever its family: the PDF's shape is a matter of
    # adhesion, and the stored configurations may come from any family.
    if not len(idx := ctx.by_eta_star(ok, 6, prefer_main=False)):
        raise _Skip("no run has stored contacts with a fitted force tail")
    fig, (ax,) = ctx.figure(1, 1, w=5.4)
    colour, edges, drawn = ctx.eta_star_colours(fig, [ax], idx), np.linspace(-1, 3, 41), []
    for i in idx:
        a, used = ctx.run(i)["attrs"], t["used"][i]
        x = ctx.run(i)["final"]["contacts"][:, 2] / (a["sigma_c_mpa"] * 1e6 * a["diameter_m"] ** 2)
        centres, density = force_pdf(x, edges)
        density = density * np.mean((x >= edges[0]) & (x <= edges[-1]))  # over all forces
        pos, c = density > 0, colour(i)
        drawn.append(density[pos])
        ax.plot(centres[pos], density[pos], "o-", lw=0.6, ms=4, color=c, mfc=c if used else "none",
                label=rf"$\eta^* = {_g(t['eta_star'][i])}$" + ("" if used else " (flagged)"))
        for rate, lo, hi in ((t["beta_minus"][i], -0.5, 0.0), (-t["beta_plus"][i], 0.0, 1.5)):
            tail = pos & (centres >= lo) & (centres <= hi)
            if np.isfinite(rate) and np.any(tail):  # prefactor: least squares in ln P
                pref = np.mean(np.log(density[tail]) - rate * centres[tail])
                xs = np.linspace(lo, hi, 20)
                ax.plot(xs, np.exp(pref + rate * xs), "-", lw=2.0, color=c, alpha=0.8)
    ax.plot([], [], "k-", lw=2, label=r"fitted tails $e^{\beta^- x}$, $e^{-\beta^+ x}$")
    _style_axes(ax, r"$x = f_n/f_c$,  $f_c = \sigma_c d^2$ (tensile $< 0$)",
                "probability density $P(x)$", logy=True)
    if len(drawn := np.concatenate(drawn)):  # the data set the scale; steep tails are cut
        ax.set_ylim(drawn.min() / 5, drawn.max() * 5)
    ax.set_xlim(edges[0], edges[-1])
    ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(r"Normal-force distribution (colour: $\eta^*$)", fontsize=10)
    return fig


def fig_force_network(ctx):
    if not len(idx := ctx.by_eta_star(ctx.having("final", "contacts", "positions"), 2)):
        raise _Skip("no run has stored positions and contacts")
    fig, axes = ctx.figure(1, len(idx), w=3.6, h=4.8, extra=0.4)
    for ax, i in zip(axes, idx, strict=True):
        run, t = ctx.run(i), ctx.t
        d = float(run["attrs"]["diameter_m"])
        pos, c = run["final"]["positions"] / d, run["final"]["contacts"]
        box = run["final"].get("box_m")
        # Stored positions are measured from the lower walls' corner.
        lo, hi = ((np.zeros(3), box / d) if box is not None
                  else (pos.min(0) - 0.5, pos.max(0) + 0.5))
        inside = np.abs(pos[:, 1] - 0.5 * (lo[1] + hi[1])) < 1.5
        a, b = c[:, 0].astype(int), c[:, 1].astype(int)  # particle-particle contacts
        keep = inside[a] & inside[b]
        fn = c[keep, 2]
        ax.add_collection(PatchCollection([Circle((q[0], q[2]), 0.5) for q in pos[inside]],
                                          facecolor="0.88", edgecolor="0.65", lw=0.4))
        ax.add_patch(Rectangle((lo[0], lo[2]), hi[0] - lo[0], hi[2] - lo[2], fill=False, lw=0.8))
        if len(fn):
            seg = np.stack([pos[a[keep]][:, [0, 2]], pos[b[keep]][:, [0, 2]]], axis=1)
            ax.add_collection(LineCollection(seg, colors=np.where(fn > 0, "red", "blue"),
                                             linewidths=0.3 + 3.5 * np.abs(fn) / np.abs(fn).max()))
        ax.set(aspect="equal", xlim=(lo[0] - 0.5, hi[0] + 0.5), ylim=(lo[2] - 0.5, hi[2] + 0.5),
               xlabel="$x/d$", ylabel="$z/d$")
        flag = "" if t["used"][i] else f"\nflagged: {t['flags'][i]}"
        ax.set_title(", ".join(_param(k, t[k][i]) for k in ("sigma_c", "pressure", "sigma_e"))
                     + f"\n$\\eta^* = {_g(t['eta_star'][i])}${flag}", fontsize=8)
    fig.legend(handles=[ax.plot([], [], color="red", label="compressive $f_n > 0$")[0],
                        ax.plot([], [], color="blue", label="tensile $f_n < 0$")[0]],
               loc="outside lower center", ncols=2, fontsize=8, frameon=False, title_fontsize=8,
               title=r"slice $|y - y_c| < 1.5\,d$; line width $\propto |f_n|/\max|f_n|$")
    return fig


def _scatters(title, colour, marker, select, panels, overlay=None):
    """A scatter figure: panels "x:y x:y ..." (table keys), colour/marker parameters."""
    return functools.partial(_scatter_figure, panels=[p.split(":") for p in panels.split()],
                             select=select, colour=colour, marker=marker, title=title,
                             overlay=overlay)


P, SE = "pressure", "sigma_e"
MID_SE, MID_P = functools.partial(_sel_main, key=SE), functools.partial(_sel_main, key=P)
FIGURES = [  # (file stem, drawing function)
    ("series_e_Z", fig_series_e_Z),
    ("e_vs_p", _scatters("Void ratio", "sigma_c", None, MID_SE, "pressure:void_ratio")),
    ("e_vs_sigma_c_fixed_p", _scatters("Void ratio", SE, None, MID_P, "sigma_c:void_ratio")),
    ("e_vs_sigma_c_fixed_sigma_e", _scatters("Void ratio", P, None, MID_SE, "sigma_c:void_ratio")),
    ("e_vs_eta", _scatters("Void ratio", P, SE, _sel_main, "eta:void_ratio")),
    ("e_phi_vs_eta_star", _scatters("Void ratio and packing fraction", P, SE, _sel_main,
                                    "eta_star:void_ratio eta_star:packing_fraction")),
    ("e_max_vs_p", fig_e_max_vs_p),
    ("e_r_vs_eta_star", _scatters(
        "Reduced void ratio and packing fraction", P, SE, _sel_main, "eta_star:e_r eta_star:phi_r",
        functools.partial(_master, stem="e_r_vs_eta_star"))),
    ("s_vs_eta_star", _scatters("Master curve", P, SE, _sel_main, "eta_star:s",
                                functools.partial(_master, stem="s_vs_eta_star"))),
    ("e_r_vs_x", _scatters(
        "Reduced void ratio and packing fraction", P, SE, _sel_main, "x:e_r x:phi_r",
        functools.partial(_master, stem="e_r_vs_x"))),
    ("s_vs_x", _scatters("Master curve", P, SE, _sel_main, "x:s",
                         functools.partial(_master, stem="s_vs_x"))),
    ("damping_collapse", _scatters("Damping collapse", "alpha_n", "sigma_c", _sel_damping,
                                   "eta_star:void_ratio a_eta_star:void_ratio "
                                   "a14_eta_star:void_ratio am14_eta_star:void_ratio")),
    ("wall_mass_series", functools.partial(_family_series, family="wall_mass")),
    ("initial_void_series", functools.partial(_family_series, family="initial_void")),
    ("profiles", fig_profiles),
    ("Z_pm_vs_eta", _scatters("Compressive and tensile coordination", P, SE, _sel_main,
                              "eta:Z_plus eta:Z_minus eta_star:Z_plus eta_star:Z_minus")),
    ("e_r_vs_Zminus_over_Z", _scatters("Reduced void ratio", P, SE, _sel_main, "Zm_over_Z:e_r")),
    ("force_pdf", fig_force_pdf),
    ("beta_vs_eta", _scatters("Force-tail exponents", P, SE, _sel_main, "eta:beta_plus "
                              "eta:beta_minus eta_star:beta_plus eta_star:beta_minus")),
    ("force_network", fig_force_network),
]


def make_figures(runs, analysis, out_dir, formats=("png", "pdf"),
                 progress=None) -> tuple[list[Path], list[str]]:
    """Draw every figure the data allow into out_dir/<stem>.<fmt> (out_dir is created).
    ``progress(i, n, stem)``, if given, is called before each of the n figure kinds.

    runs: as from ``store.read_runs``; analysis: as from ``scaling.analyse`` (its ``table`` is
    needed; e_max_points, e_max_fit, master may be None).  Returns (files written, notices):
    "<stem>: skipped, <why>" per skipped figure, and one per figure drawn without its fit.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    try:
        ctx = _Ctx(runs, analysis)
    except _Skip as why:
        return files, [f"{stem}: skipped, {why}" for stem, _ in FIGURES]
    for i, (stem, draw) in enumerate(FIGURES):
        if progress is not None:
            progress(i, len(FIGURES), stem)
        try:
            with np.errstate(all="ignore"):
                _pad_edges(fig := draw(ctx))
                _tidy_log_axes(fig)
                for fmt in formats:
                    fig.savefig(out / f"{stem}.{fmt}", dpi=150)
                    files.append(out / f"{stem}.{fmt}")
        except _Skip as why:
            ctx.notes.append(f"{stem}: skipped, {why}")
        except (KeyError, ValueError, TypeError, IndexError, AttributeError,
                ZeroDivisionError) as err:  # malformed data: skip this figure, keep going
            ctx.notes.append(f"{stem}: skipped, unusable data ({type(err).__name__}: {err})")
    return files, ctx.notes
