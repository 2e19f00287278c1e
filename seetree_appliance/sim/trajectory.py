"""Ground-truth vehicle trajectories: full-row traversals and headland turns.

A path is built in the world's block frame as a curvature profile over arc length
(straights and arcs, curvature ramps of `curvature_smoothing_m`, so curvature-continuous),
then a smooth random lateral offset (a slow drift plus a faster heading wobble) is laid
across it, and the result is timed by a smooth speed profile. Vehicle heading is the
direction of travel (no side slip). All randomness comes from the injected generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from seetree_appliance.sim.config import TrajectoryConfig
from seetree_appliance.sim.paths import (box_smooth, cumulative_trapezoid, integrate_curvature,
                                         smooth_noise, smoothstep, turn_segments)
from seetree_appliance.sim.world import HEADLAND, World

TRAVERSAL, TURN = "traversal", "turn"


def wrap_angle(a):
    """Wrap to [-pi, pi)."""
    return (np.asarray(a, float) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Ground truth sampled at `rate_hz` (time from 0 s). Map frame; arrays read-only.

    heading_rad: direction of travel, CCW from the map x axis, wrapped to [-pi, pi).
    alley: alley index per sample (World numbering), -1 (HEADLAND) outside the alleys.
    """

    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    v_mps: np.ndarray
    yaw_rate_rps: np.ndarray
    alley: np.ndarray
    cumulative_distance_m: np.ndarray
    kind: str = TRAVERSAL
    from_alley: int = -1
    to_alley: int = -1
    direction: int = 1          # traversals: +1 along the block's +u; turns: the block end (+1 far, -1 near)
    label: str = ""

    def __len__(self) -> int:
        return int(self.t_s.size)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    @property
    def length_m(self) -> float:
        return float(self.cumulative_distance_m[-1])

    @property
    def xy_m(self) -> np.ndarray:
        return np.column_stack([self.x_m, self.y_m])

    def heading_unwrapped_rad(self) -> np.ndarray:
        return np.unwrap(self.heading_rad)

    def sample(self, t_s) -> dict[str, np.ndarray]:
        """Linear interpolation of the truth at times t_s (heading interpolated unwrapped)."""
        t = np.clip(np.asarray(t_s, float), self.t_s[0], self.t_s[-1])
        th = np.interp(t, self.t_s, self.heading_unwrapped_rad())
        return {"x_m": np.interp(t, self.t_s, self.x_m), "y_m": np.interp(t, self.t_s, self.y_m),
                "heading_unwrapped_rad": th, "heading_rad": wrap_angle(th),
                "v_mps": np.interp(t, self.t_s, self.v_mps),
                "yaw_rate_rps": np.interp(t, self.t_s, self.yaw_rate_rps),
                "distance_m": np.interp(t, self.t_s, self.cumulative_distance_m)}


def _lateral_offset(n: int, ds: float, cfg: TrajectoryConfig, rng: np.random.Generator) -> np.ndarray:
    slow = cfg.lateral_offset_sd_m * smooth_noise(n, cfg.lateral_offset_correlation_m / ds, rng)
    fast_sd = np.radians(cfg.heading_wobble_sd_deg) * cfg.heading_wobble_correlation_m * np.sqrt(2.0)
    fast = fast_sd * smooth_noise(n, cfg.heading_wobble_correlation_m / ds, rng)
    lim = cfg.lateral_offset_max_m
    return lim * np.tanh((slow + fast) / lim)


def _build(world: World, u0: float, v0: float, heading0: float, segments, cfg: TrajectoryConfig,
           rng: np.random.Generator, *, speed_mps: float, end_v_target: float | None = None,
           **meta) -> Trajectory:
    """segments: (length m, curvature 1/m, is_turn) in the block frame, starting at (u0, v0)."""
    lengths = np.array([s[0] for s in segments], float)
    total = float(lengths.sum())
    n = max(int(np.ceil(total / cfg.path_step_m)) + 1, 3)
    s = np.linspace(0.0, total, n)
    ds = s[1] - s[0]
    seg = np.minimum(np.searchsorted(np.cumsum(lengths), s, side="right"), len(segments) - 1)
    kappa = np.array([c[1] for c in segments], float)[seg]
    turning = np.array([c[2] for c in segments], bool)[seg]
    kappa = box_smooth(kappa, cfg.curvature_smoothing_m / ds)
    u, v, th = integrate_curvature(kappa, ds, u0, v0, heading0)
    delta = _lateral_offset(n, ds, cfg, rng)
    if end_v_target is not None and turning.any():
        # Shift the path across during the turn so that it ends on the target centre line.
        idx = np.flatnonzero(turning)
        ramp = smoothstep((s - s[idx[0]]) / max(s[idx[-1]] - s[idx[0]], ds))
        normal_v = np.cos(th[-1])
        if abs(normal_v) > 0.5:
            delta = delta + ramp * (end_v_target - v[-1]) / normal_v
    u, v = u - delta * np.sin(th), v + delta * np.cos(th)
    du, dv = np.gradient(u, ds), np.gradient(v, ds)
    heading = np.unwrap(np.arctan2(dv, du))
    step = np.hypot(np.diff(u), np.diff(v))
    s_true = np.concatenate([[0.0], np.cumsum(step)])
    curvature = np.gradient(heading, s_true)
    # Slow down before the turn and speed up after it: the ramps lie outside the turn.
    slow = turning.copy()
    if turning.any():
        idx = np.flatnonzero(turning)
        half = cfg.speed_transition_m / 2
        slow = (s >= s[idx[0]] - half) & (s <= s[idx[-1]] + half)
    turn_w = smoothstep(box_smooth(slow.astype(float), max(cfg.speed_transition_m, ds) / ds))
    v_nom = speed_mps + (cfg.turn_speed_mps - speed_mps) * turn_w
    speed = v_nom * (1.0 + cfg.speed_variation_sd_frac * smooth_noise(n, cfg.speed_correlation_m / ds, rng))
    speed = np.maximum(speed, 0.2 * v_nom)
    t_path = cumulative_trapezoid(1.0 / speed, np.diff(s_true))
    t = np.arange(0.0, t_path[-1], 1.0 / cfg.rate_hz)
    s_t = np.interp(t, t_path, s_true)
    u_t, v_t = np.interp(s_t, s_true, u), np.interp(s_t, s_true, v)
    xy = world.from_block(u_t, v_t)
    heading_t = np.interp(s_t, s_true, heading) + world.block_heading_rad
    speed_t = np.interp(s_t, s_true, speed)
    arrays = dict(t_s=t, x_m=xy[:, 0].copy(), y_m=xy[:, 1].copy(), heading_rad=wrap_angle(heading_t),
                  v_mps=speed_t, yaw_rate_rps=np.interp(s_t, s_true, curvature) * speed_t,
                  alley=world.alley_at(xy), cumulative_distance_m=s_t)
    for arr in arrays.values():
        arr.setflags(write=False)
    return Trajectory(**arrays, **meta)


def row_traversal(world: World, alley: int, direction: int, rng: np.random.Generator,
                  speed_mps: float | None = None, config: TrajectoryConfig | None = None) -> Trajectory:
    """Drive alley `alley` from one headland to the other: +1 along the block's +u, -1 against."""
    cfg = config or world.config.trajectory
    if not 0 <= alley < world.n_alleys:
        raise ValueError(f"alley {alley} does not exist (0..{world.n_alleys - 1})")
    if direction not in (1, -1):
        raise ValueError("direction must be +1 or -1")
    al = world.alleys[alley]
    c = world.config.world.headland_clearance_m
    ua, ub = (al.start_u_m - c, al.end_u_m + c) if direction > 0 else (al.end_u_m + c, al.start_u_m - c)
    va, vb = float(al.centre_v_m(ua)), float(al.centre_v_m(ub))
    length = float(np.hypot(ub - ua, vb - va))
    return _build(world, ua, va, float(np.arctan2(vb - va, ub - ua)), [(length, 0.0, False)], cfg, rng,
                  speed_mps=cfg.speed_mps if speed_mps is None else speed_mps,
                  kind=TRAVERSAL, from_alley=alley, to_alley=alley, direction=direction,
                  label=f"traversal alley {alley} dir {direction:+d}")


def headland_turn(world: World, from_alley: int, to_alley: int, rng: np.random.Generator,
                  lead_in_m: float = 10.0, lead_out_m: float = 10.0, end: int | None = None,
                  config: TrajectoryConfig | None = None) -> Trajectory:
    """Leave `from_alley` at block end `end` (+1 far/+u end, -1 near end; None: drawn), turn in
    the headland and enter `to_alley` (the same alley: a loop turn; another: a U-turn of radius
    half the spacing, or a loop where that is tighter than min_turn_radius_m)."""
    cfg = config or world.config.trajectory
    for k in (from_alley, to_alley):
        if not 0 <= k < world.n_alleys:
            raise ValueError(f"alley {k} does not exist (0..{world.n_alleys - 1})")
    if end is None:
        end = int(rng.choice([-1, 1]))
    if end not in (1, -1):
        raise ValueError("end must be +1 or -1")
    a, b = world.alleys[from_alley], world.alleys[to_alley]
    c = world.config.world.headland_clearance_m
    if end > 0:
        u_exit = max(a.end_u_m, b.end_u_m) + c
        u_in, u_out = a.end_u_m - lead_in_m, b.end_u_m - lead_out_m
    else:
        u_exit = min(a.start_u_m, b.start_u_m) - c
        u_in, u_out = a.start_u_m + lead_in_m, b.start_u_m + lead_out_m
    shift = float(b.centre_v_m(u_exit) - a.centre_v_m(u_exit))
    side = int(np.sign(shift * end)) if from_alley != to_alley else int(rng.choice([-1, 1]))
    lateral = abs(shift)
    radius = max(cfg.min_turn_radius_m, min(lateral, world.row_spacing_m) / 2)
    segs = [(abs(u_exit - u_in), 0.0, False)]
    segs += [(length, k, True) for length, k in turn_segments(lateral, side, radius)]
    segs.append((abs(u_exit - u_out), 0.0, False))
    heading0 = (0.0 if end > 0 else np.pi) + np.arctan(a.centre_b)
    kind = "loop" if lateral < 2 * radius - 1e-9 else "U"
    return _build(world, u_in, float(a.centre_v_m(u_in)), heading0, segs, cfg, rng,
                  speed_mps=cfg.speed_mps, end_v_target=float(b.centre_v_m(u_out)),
                  kind=TURN, from_alley=from_alley, to_alley=to_alley, direction=end,
                  label=f"turn alley {from_alley} -> {to_alley} at end {end:+d} ({kind}, r {radius:.2f} m)")


def standard_traversals(world: World, n: int = 12, rng: np.random.Generator | None = None,
                        config: TrajectoryConfig | None = None) -> list[Trajectory]:
    """`n` distinct full-row traversals spread evenly over the block, alternating directions."""
    if rng is None:
        raise TypeError("standard_traversals needs a numpy.random.Generator (rng)")
    interior = list(world.interior_alleys)
    if len(interior) >= n:
        picks = [(interior[i], 1 if j % 2 == 0 else -1)
                 for j, i in enumerate(np.round(np.linspace(0, len(interior) - 1, n)).astype(int))]
    else:
        order = interior + [0, world.n_alleys - 1] if world.n_alleys > 1 else [0]
        combos = [(k, d) for d in (1, -1) for k in order]
        if len(combos) < n:
            raise ValueError(f"the block has only {len(combos)} distinct traversals, {n} asked")
        combos = [(k, d) for k in order for d in (1, -1)]
        idx = np.unique(np.round(np.linspace(0, len(combos) - 1, n)).astype(int))
        picks = sorted(combos[i] for i in idx)
    return [row_traversal(world, k, d, r, config=config) for (k, d), r in zip(picks, rng.spawn(len(picks)))]


def turn_candidates(world: World) -> dict[str, list[tuple[int, int, int]]]:
    """Distinct (from_alley, to_alley, end) turns: 'same' (loop) and 'adjacent'."""
    n = world.n_alleys
    same = [(k, k, e) for e in (1, -1) for k in range(n)]
    adjacent = [(k, j, e) for e in (1, -1) for k in range(n) for j in (k - 1, k + 1) if 0 <= j < n]
    return {"same": same, "adjacent": adjacent}


def standard_turns(world: World, n: int = 43, rng: np.random.Generator | None = None,
                   same_frac: float = 1 / 3, config: TrajectoryConfig | None = None) -> list[Trajectory]:
    """`n` distinct headland turns: about `same_frac` loop turns back into the same alley, the
    rest U-turns into an adjacent alley, each split evenly between the block's two ends."""
    if rng is None:
        raise TypeError("standard_turns needs a numpy.random.Generator (rng)")
    cand = turn_candidates(world)
    if len(cand["same"]) + len(cand["adjacent"]) < n:
        raise ValueError(f"the block has only {len(cand['same']) + len(cand['adjacent'])} distinct turns, {n} asked")
    n_same = min(int(round(n * same_frac)), len(cand["same"]))
    n_adj = n - n_same
    if n_adj > len(cand["adjacent"]):
        n_adj = len(cand["adjacent"])
        n_same = n - n_adj
    picks: list[tuple[int, int, int]] = []
    for name, count in (("same", n_same), ("adjacent", n_adj)):
        by_end = {e: [c for c in cand[name] if c[2] == e] for e in (1, -1)}
        want = {1: (count + 1) // 2, -1: count // 2}
        if want[1] > len(by_end[1]):
            want = {1: len(by_end[1]), -1: count - len(by_end[1])}
        if want[-1] > len(by_end[-1]):
            want = {1: count - len(by_end[-1]), -1: len(by_end[-1])}
        for e in (1, -1):
            chosen = rng.choice(len(by_end[e]), size=want[e], replace=False)
            picks += [by_end[e][i] for i in sorted(chosen)]
    return [headland_turn(world, f, t, r, end=e, config=config)
            for (f, t, e), r in zip(picks, rng.spawn(len(picks)))]


__all__ = ["HEADLAND", "TRAVERSAL", "TURN", "Trajectory", "row_traversal", "headland_turn",
           "standard_traversals", "standard_turns", "turn_candidates", "wrap_angle", "demo_drive"]


def demo_drive(world: World, rng: np.random.Generator, row_lead_m: float = 40.0,
               next_row_m: float = 25.0) -> Trajectory:
    """A stretch of one interior alley, a headland turn and a stretch of the adjacent alley."""
    interior = list(world.interior_alleys) or [0]
    alley = int(interior[rng.integers(len(interior))])
    nxt = alley + 1 if alley + 1 < max(world.n_alleys - 1, 2) else alley - 1
    a, b = world.alleys[alley], world.alleys[nxt]
    clear = world.config.world.headland_clearance_m
    lead_in = min(row_lead_m, a.end_u_m - a.start_u_m + clear)
    lead_out = min(next_row_m, b.end_u_m - b.start_u_m + clear)
    end = int(rng.choice([-1, 1]))
    return headland_turn(world, alley, nxt, rng, lead_in_m=lead_in, lead_out_m=lead_out, end=end)


def serpentine_drive(world: World, rng: np.random.Generator, n_rows: int = 5,
                     first_alley: int | None = None) -> Trajectory:
    """`n_rows` whole alleys driven one after the other, with a headland turn between each pair
    (the way a sprayer covers a block): the long drive of the appliance's soak.

    Built from headland turns whose lead-in is the whole alley; each piece is shifted onto the
    end of the one before (a few cm: the pieces' lateral wander differs), so the path and its
    headings are continuous; times and distances run on."""
    if n_rows < 2:
        raise ValueError(f"a serpentine needs at least 2 rows (got {n_rows})")
    if world.n_alleys < 2:
        raise ValueError("a serpentine needs a block with at least 2 alleys")
    interior = list(world.interior_alleys) or list(range(world.n_alleys))
    start = int(interior[0] if first_alley is None else first_alley)
    step = 1 if start + n_rows - 1 < world.n_alleys else -1
    alleys = [start + step * k for k in range(n_rows)]
    if min(alleys) < 0 or max(alleys) >= world.n_alleys:
        raise ValueError(f"{n_rows} rows from alley {start} do not fit in the block's {world.n_alleys} alleys")
    pieces: list[Trajectory] = []
    end, lead_out_m = 1, 2.0
    for k, (a, b) in enumerate(zip(alleys[:-1], alleys[1:])):
        al = world.alleys[a]
        length = al.end_u_m - al.start_u_m
        lead_in = length if k == 0 else length - lead_out_m
        last = k == len(alleys) - 2
        bl = world.alleys[b]
        pieces.append(headland_turn(world, a, b, rng, lead_in_m=lead_in,
                                    lead_out_m=(bl.end_u_m - bl.start_u_m) if last else lead_out_m, end=end))
        end = -end
    return join_pieces(world, pieces, from_alley=alleys[0], to_alley=alleys[-1],
                       label=f"serpentine alleys {alleys[0]}..{alleys[-1]} ({n_rows} rows, {n_rows - 1} turns)")


def join_pieces(world: World, pieces: list[Trajectory], *, from_alley: int, to_alley: int, label: str,
                blend_m: float = 3.0) -> Trajectory:
    """One continuous trajectory from consecutive pieces: times and distances run on, and each
    later piece is bent onto the end of the one before over its first `blend_m` metres (a cubic
    Hermite offset that matches position and direction at the joint and fades to nothing), so the
    path, its heading and yaw rate stay continuous."""
    t_parts, x_parts, y_parts, v_parts, d_parts = [], [], [], [], []
    for i, p in enumerate(pieces):
        x, y = p.x_m.copy(), p.y_m.copy()
        t, d = p.t_s.copy(), p.cumulative_distance_m.copy()
        v = p.v_mps
        if i:
            x0, y0 = x_parts[-1][-1], y_parts[-1][-1]
            h_end = math.atan2(y0 - y_parts[-1][-2], x0 - x_parts[-1][-2])
            h_start = math.atan2(y[1] - y[0], x[1] - x[0])
            w = np.clip(d / blend_m, 0.0, 1.0)
            h00, h10 = 2 * w**3 - 3 * w**2 + 1, w**3 - 2 * w**2 + w
            x = x + (x0 - x[0]) * h00 + (math.cos(h_end) - math.cos(h_start)) * blend_m * h10
            y = y + (y0 - y[0]) * h00 + (math.sin(h_end) - math.sin(h_start)) * blend_m * h10
            t, x, y, d, v = t[1:] - t[0] + t_parts[-1][-1], x[1:], y[1:], d[1:] + d_parts[-1][-1], v[1:]
        t_parts.append(t)
        x_parts.append(x)
        y_parts.append(y)
        v_parts.append(v)
        d_parts.append(d)
    t, x, y = np.concatenate(t_parts), np.concatenate(x_parts), np.concatenate(y_parts)
    heading = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    arrays = dict(t_s=t, x_m=x, y_m=y, heading_rad=wrap_angle(heading), v_mps=np.concatenate(v_parts),
                  yaw_rate_rps=np.gradient(heading, t), alley=world.alley_at(np.column_stack([x, y])),
                  cumulative_distance_m=np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))]))
    for arr in arrays.values():
        arr.setflags(write=False)
    return Trajectory(**arrays, kind=TURN, from_alley=from_alley, to_alley=to_alley, direction=1, label=label)
