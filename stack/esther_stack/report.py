"""A match's report: trials from the world's events, predictions, the Table I summary and figures.

The same :class:`TrialLog` is fed by ``esther sim`` (over zenoh, in real time) and by
``esther bench table1`` (in the harness, in virtual time).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from esther_shared import schemas as s

FRACTIONS = tuple(round(0.05 * i, 2) for i in range(1, 20))  # 5% .. 95% of the flight


@dataclass
class Trial:
    trial: int
    t_launch: float = math.nan
    launch_position: tuple[float, float, float] = (math.nan,) * 3
    launch_velocity: tuple[float, float, float] = (math.nan,) * 3
    launch_spin: tuple[float, float, float] = (math.nan,) * 3
    t_cross: float = math.nan
    cross_point: tuple[float, float, float] = (math.nan,) * 3
    cross_velocity: tuple[float, float, float] = (math.nan,) * 3
    bounces_before_plane: int = 0
    t_contact: float = math.nan
    contact_point: tuple[float, float, float] = (math.nan,) * 3
    return_velocity: tuple[float, float, float] = (math.nan,) * 3
    outcome: str = ""
    detail: str = ""
    chair_moved_m: float = math.nan
    # (fraction of the flight, |y error|, |z error|, t_cross error, confident) per prediction
    predictions: list[tuple[float, float, float, float, bool]] = field(default_factory=list)

    @property
    def launch_speed(self) -> float:
        return float(np.linalg.norm(self.launch_velocity))

    def launch_distance(self, plane_x: float) -> float:
        return float(self.launch_position[0] - plane_x)

    @property
    def time_to_plane(self) -> float:
        return self.t_cross - self.t_launch

    def complete(self) -> bool:
        return bool(self.outcome)


class TrialLog:
    """Collects trial events and predictions; pure (no I/O until ``write``)."""

    def __init__(self, plane_x: float) -> None:
        self.plane_x = plane_x
        self.trials: dict[int, Trial] = {}
        # (stamp, t_cross, point, confident, plane_x) of predictions on planes near the scenario's
        self._predictions: list[tuple[float, float, tuple[float, float, float], bool, float]] = []
        self.stats: dict[str, s.ServiceStats] = {}
        self.health: dict[str, s.Health] = {}

    def on_event(self, e: s.TrialEvent) -> None:
        tr = self.trials.setdefault(e.trial, Trial(e.trial))
        if e.kind == s.TrialEventKind.LAUNCH:
            tr.t_launch, tr.launch_position, tr.launch_velocity, tr.launch_spin = (
                e.stamp, e.position, e.velocity, e.spin)
        elif e.kind == s.TrialEventKind.BOUNCE and math.isnan(tr.t_cross):
            tr.bounces_before_plane += 1
        elif e.kind == s.TrialEventKind.CROSS_PLANE and math.isnan(tr.t_cross):
            tr.t_cross, tr.cross_point, tr.cross_velocity = e.stamp, e.position, e.velocity
        elif e.kind == s.TrialEventKind.CONTACT:
            tr.t_contact, tr.contact_point, tr.return_velocity = e.stamp, e.position, e.velocity
        elif e.kind == s.TrialEventKind.OUTCOME and e.outcome is not None:
            tr.outcome = e.outcome.value
            tr.detail = e.detail
            tr.chair_moved_m = e.chair_moved_m if e.chair_moved_m is not None else math.nan
            self._score(tr)

    # The strategizer's plane follows the chair's x (a few mm to cm off the scenario's): such a
    # prediction is scored against the truth carried along the ball's velocity to its plane.
    PLANE_TOLERANCE_M = 0.3

    def on_prediction(self, p: s.BallPrediction) -> None:
        if p.crosses and abs(p.plane_x - self.plane_x) < self.PLANE_TOLERANCE_M:
            self._predictions.append((p.stamp, p.t_cross, p.point, p.confident, p.plane_x))

    def on_stats(self, m: s.ServiceStats) -> None:
        self.stats[f"{m.service}/{m.instance}"] = m

    def on_health(self, m: s.Health) -> None:
        self.health[f"{m.service}/{m.instance}"] = m

    def _score(self, tr: Trial) -> None:
        """Prediction errors over the incoming flight, against the truth at the plane."""
        if math.isnan(tr.t_cross) or math.isnan(tr.t_launch):
            return
        flight = tr.t_cross - tr.t_launch
        vx, vy, vz = tr.cross_velocity
        keep = []
        for stamp, t_cross, point, confident, px in self._predictions:
            if tr.t_launch <= stamp <= tr.t_cross:
                frac = (stamp - tr.t_launch) / flight
                dt = (px - self.plane_x) / vx if abs(vx) > 1e-6 else 0.0
                y, z = tr.cross_point[1] + vy * dt, tr.cross_point[2] + vz * dt - 4.905 * dt * dt
                tr.predictions.append((frac, abs(point[1] - y), abs(point[2] - z), abs(t_cross - (tr.t_cross + dt)),
                                       confident))
            elif stamp > tr.t_cross:
                keep.append((stamp, t_cross, point, confident, px))
        self._predictions = keep

    # ------------------------------------------------------------------ summary
    def done(self) -> list[Trial]:
        return [t for _, t in sorted(self.trials.items()) if t.complete()]

    def summary(self, reach_half_width_m: float | None = None) -> dict[str, Any]:
        trials = self.done()
        n = len(trials)
        if n == 0:
            return {"trials": 0, "hit_rate": 0.0, "success_rate": 0.0, "per_trial": []}
        outcomes = [t.outcome for t in trials]
        hits = sum(o in ("success", "hit_unsuccessful") for o in outcomes)
        ys = np.array([t.cross_point[1] for t in trials if not math.isnan(t.t_cross)])
        zs = np.array([t.cross_point[2] for t in trials if not math.isnan(t.t_cross)])
        ttp = np.array([t.time_to_plane for t in trials if not math.isnan(t.t_cross)])
        moved = np.array([t.chair_moved_m for t in trials])
        out: dict[str, Any] = {
            "trials": n,
            "hit_rate": hits / n,
            "success_rate": outcomes.count("success") / n,
            "outcomes": {k: outcomes.count(k) for k in ("success", "hit_unsuccessful", "miss")},
            "launch_distance_m": float(np.mean([t.launch_distance(self.plane_x) for t in trials])),
            "launch_speed_mps": float(np.mean([t.launch_speed for t in trials])),
            "lateral_iqr_m": float(np.subtract(*np.percentile(ys, [75, 25]))) if ys.size else math.nan,
            "lateral_std_m": float(np.std(ys, ddof=1)) if ys.size > 1 else math.nan,
            "height_mean_m": float(np.mean(zs)) if zs.size else math.nan,
            "height_std_m": float(np.std(zs, ddof=1)) if zs.size > 1 else math.nan,
            "time_to_plane_s": {"mean": float(np.mean(ttp)), "min": float(np.min(ttp)), "max": float(np.max(ttp))}
            if ttp.size else {},
            "chair_moved_m": {"mean": float(np.nanmean(moved)), "max": float(np.nanmax(moved))}
            if np.isfinite(moved).any() else {},
            "success_by_chair_move": self.success_by_move(trials),
            "prediction_error_by_fraction": self.error_by_fraction(trials),
            "per_trial": [self.row(t) for t in trials],
        }
        return out

    @staticmethod
    def success_by_move(trials: list[Trial]) -> list[dict[str, float]]:
        bins = [(0.0, 0.25), (0.25, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 2.0), (2.0, math.inf)]
        out = []
        for lo, hi in bins:
            sel = [t for t in trials if lo <= t.chair_moved_m < hi]
            if sel:
                out.append({"from_m": lo, "to_m": hi if math.isfinite(hi) else -1.0, "trials": len(sel),
                            "success_rate": sum(t.outcome == "success" for t in sel) / len(sel)})
        return out

    @staticmethod
    def error_by_fraction(trials: list[Trial]) -> list[dict[str, float]]:
        out = []
        for f in FRACTIONS:
            ey, ez, et = [], [], []
            for t in trials:
                near = [p for p in t.predictions if abs(p[0] - f) <= 0.025]
                if near:
                    p = near[-1]
                    ey.append(p[1])
                    ez.append(p[2])
                    et.append(p[3])
            if ey:
                out.append({"fraction": f, "n": len(ey),
                            "y_mean_m": float(np.mean(ey)), "y_std_m": float(np.std(ey)),
                            "z_mean_m": float(np.mean(ez)), "z_std_m": float(np.std(ez)),
                            "t_mean_s": float(np.mean(et)), "t_std_s": float(np.std(et))})
        return out

    def row(self, t: Trial) -> dict[str, Any]:
        return {
            "trial": t.trial,
            "outcome": t.outcome,
            "detail": t.detail,
            "launch_speed_mps": round(t.launch_speed, 4),
            "launch_distance_m": round(t.launch_distance(self.plane_x), 4),
            "time_to_plane_s": round(t.time_to_plane, 4),
            "cross_y_m": round(t.cross_point[1], 4),
            "cross_z_m": round(t.cross_point[2], 4),
            "bounces_before_plane": t.bounces_before_plane,
            "chair_moved_m": round(t.chair_moved_m, 4),
            "contact_time_s": round(t.t_contact - t.t_launch, 4) if not math.isnan(t.t_contact) else math.nan,
            "return_speed_mps": round(float(np.linalg.norm(t.return_velocity)), 4),
        }

    # ------------------------------------------------------------------ files
    def write(self, folder: Path, extra: dict[str, Any] | None = None, figures: bool = True,
              reach: Any = None) -> dict[str, Any]:
        folder.mkdir(parents=True, exist_ok=True)
        summary = self.summary()
        if extra:
            summary.update(extra)
        (folder / "summary.json").write_text(json.dumps(_finite(summary), indent=2))
        rows = summary["per_trial"]
        with (folder / "trials.csv").open("w", newline="") as f:
            if rows:
                w = csv.DictWriter(f, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(rows)
        if figures and rows:
            plot_figures(self, summary, folder, reach)
        return summary


def _finite(obj: Any) -> Any:
    """JSON has no NaN: write null instead."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def plot_figures(log: TrialLog, summary: dict[str, Any], folder: Path, reach: Any = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trials = log.done()
    # 1. outcome table
    fig, ax = plt.subplots(figsize=(7, 1.8))
    ax.axis("off")
    cells = [[f"{summary['launch_distance_m']:.1f} m", f"{summary['launch_speed_mps']:.2f} m/s",
              f"{summary['lateral_iqr_m']:.2f} / {summary['lateral_std_m']:.2f} m",
              f"{100 * summary['hit_rate']:.0f}%", f"{100 * summary['success_rate']:.0f}%", str(summary["trials"])]]
    ax.table(cellText=cells, colLabels=["launch to plane", "launch speed", "y IQR / std", "hit", "success",
                                        "trials"], loc="center")
    fig.savefig(folder / "outcomes.png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    # 2. prediction error against the fraction of flight
    eb = summary["prediction_error_by_fraction"]
    if eb:
        fig, axs = plt.subplots(1, 3, figsize=(12, 3.5))
        f = [r["fraction"] for r in eb]
        for ax, key, label in zip(axs, ("t", "y", "z"), ("crossing time (s)", "y (m)", "z (m)"), strict=True):
            unit = "s" if key == "t" else "m"
            m = np.array([r[f"{key}_mean_{unit}"] for r in eb])
            sd = np.array([r[f"{key}_std_{unit}"] for r in eb])
            ax.plot(f, m, "o-")
            ax.fill_between(f, m - sd, m + sd, alpha=0.3)
            if key != "t":
                ax.axhline(0.20, color="r", ls="--", lw=1, label="racket head (0.20 m)")
                ax.legend()
            ax.set_xlabel("fraction of the flight")
            ax.set_ylabel(f"|error| {label}")
        fig.tight_layout()
        fig.savefig(folder / "prediction_error.png", dpi=120)
        plt.close(fig)
    # 3. success against chair travel
    sb = summary["success_by_chair_move"]
    if sb:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        labels = [f"{r['from_m']:.2g}-{r['to_m']:.2g}" if r["to_m"] > 0 else f">{r['from_m']:.2g}" for r in sb]
        ax.bar(labels, [100 * r["success_rate"] for r in sb])
        for i, r in enumerate(sb):
            ax.text(i, 2, f"n={r['trials']}", ha="center")
        ax.set_xlabel("chair travel (m)")
        ax.set_ylabel("success (%)")
        ax.set_ylim(0.0, 105.0)  # a fixed scale: also readable when every trial failed
        fig.tight_layout()
        fig.savefig(folder / "success_by_chair_move.png", dpi=120)
        plt.close(fig)
    # 4. time to the plane
    ttp = [t.time_to_plane for t in trials if not math.isnan(t.t_cross)]
    if ttp:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.hist(ttp, bins=15)
        ax.set_xlabel("time from launch to the interception plane (s)")
        ax.set_ylabel("trials")
        fig.tight_layout()
        fig.savefig(folder / "time_to_plane.png", dpi=120)
        plt.close(fig)
    # 5. the balls at the interception plane, with the region reachable without moving
    pts = [(t.cross_point[1], t.cross_point[2], t.outcome) for t in trials if not math.isnan(t.t_cross)]
    if pts:
        fig, ax = plt.subplots(figsize=(6, 5))
        colours = {"success": "tab:green", "hit_unsuccessful": "tab:orange", "miss": "tab:red"}
        for outcome, c in colours.items():
            ys = [y for y, _z, o in pts if o == outcome]
            zs = [z for _y, z, o in pts if o == outcome]
            if ys:
                ax.scatter(ys, zs, c=c, label=outcome, s=18)
        if reach is not None:
            zz = np.linspace(0.84, 1.9, 60)
            yc = np.array([reach(z) for z in zz])
            ax.fill_betweenx(zz, yc - 0.125, yc + 0.125, color="grey", alpha=0.3,
                             label="reachable without moving")
        ax.set_xlabel("y at the plane (m)")
        ax.set_ylabel("z at the plane (m)")
        ax.legend(fontsize=8)
        ax.set_aspect("equal")
        fig.tight_layout()
        fig.savefig(folder / "interception_plane.png", dpi=120)
        plt.close(fig)


def asdict_trial(t: Trial) -> dict[str, Any]:
    return asdict(t)
