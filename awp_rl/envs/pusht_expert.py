"""A scripted PushT expert that plans pushes on the simulator state (REFERENCE §5).

The expert never touches the environment it acts in: it reads the state (agent position and
velocity, block pose and velocities, goal pose) from a gym_pusht ``PushTEnv`` and simulates
candidate pushes on a private ``PushTEnv`` instance whose pymunk bodies it overwrites
(deepcopy/pickle of the env fail on a cffi callback, so a second instance is the simulator).

One plan is a push primitive::

    retreat ─► collision-free path around the T ─► pre-contact point ─► contact ─► push
    (away from the block)   (visibility graph)       (on the outline normal)        (direction, length)

Candidates (contact point on the T outline, push direction, push length) are sampled, simulated
with the agent placed at the contact, and ranked by how close the block keypoints end up to the goal
keypoints; the best few are then simulated in full, approach path included, from the true state,
and the best of those is executed open loop. The expert replans when the plan is used up or when
the observed state leaves the simulated one.

Demonstration seeds start at :data:`DEMO_SEED_OFFSET` so that they never overlap the evaluation
seeds ``0 .. DEMO_SEED_OFFSET - 1``.

Example:
    >>> from awp_rl.envs.pusht_expert import DEMO_SEED_OFFSET, run_expert_episode
    >>> out = run_expert_episode(DEMO_SEED_OFFSET, max_steps=300)
    >>> out["success"], out["actions"].shape[1]
    (True, 2)
"""
from __future__ import annotations

import heapq
import math
import time
import warnings

import numpy as np

with warnings.catch_warnings():
    # pygame (imported by gym_pusht) warns about pkg_resources on import
    warnings.simplefilter("ignore")
    from gym_pusht.envs.pusht import PushTEnv

from awp_rl.envs.pusht import SIM_STATE_FIELDS, get_sim_state, set_sim_state  # the one shared copy

__all__ = [
    "DEMO_SEED_OFFSET",
    "SIM_STATE_FIELDS",
    "PushTExpert",
    "block_keypoints",
    "get_sim_state",
    "run_expert_episode",
    "set_sim_state",
]

DEMO_SEED_OFFSET = 100_000
"""First seed of expert demonstrations; evaluation uses seeds ``0 .. DEMO_SEED_OFFSET - 1``."""


AGENT_RADIUS = 15.0
ARENA_LOW, ARENA_HIGH = 23.0, 488.0  # agent centre stays inside the walls (5..506, radius 2)
SUCCESS_COVERAGE = 0.95

# The T in the block frame (origin = pymunk body position): bar and stem rectangles
# (x_min, x_max, y_min, y_max), their 8 corners as keypoints, and the outline of their union.
_RECTS = np.array([[-60.0, 60.0, 0.0, 30.0], [-15.0, 15.0, 30.0, 120.0]])
_KEYPOINTS = np.array(
    [[-60, 0], [60, 0], [60, 30], [-60, 30], [-15, 30], [15, 30], [15, 120], [-15, 120]], dtype=float
)
_OUTLINE = np.array(
    [[-60, 0], [60, 0], [60, 30], [15, 30], [15, 120], [-15, 120], [-15, 30], [-60, 30]], dtype=float
)  # counter-clockwise in the block frame, so the outward normal of edge (a, b) is (dy, -dx)


# ----------------------------------------------------------------------------- simulator state
def _unwrap(env) -> PushTEnv:
    base = getattr(env, "unwrapped", env)
    if not isinstance(base, PushTEnv):
        raise TypeError(f"expected a gym_pusht PushTEnv (or a wrapper of one), got {type(env).__name__}")
    if not hasattr(base, "block"):
        raise RuntimeError("the PushTEnv has not been reset yet: call env.reset() first")
    return base


# ----------------------------------------------------------------------------- geometry
def _rot(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def block_keypoints(pose) -> np.ndarray:
    """World coordinates ``[8, 2]`` of the T's keypoints at ``pose = (x, y, angle)``.

    Same points (in another order) as ``PushTEnv.get_keypoints``; the goal pose gives the targets.

    Example:
        >>> block_keypoints([256.0, 256.0, 0.0])[0].tolist()
        [196.0, 256.0]
    """
    return _KEYPOINTS @ _rot(pose[2]).T + np.asarray(pose[:2])


def _to_local(points: np.ndarray, pose) -> np.ndarray:
    """World points ``[N, 2]`` -> block frame of ``pose``."""
    return (np.asarray(points, dtype=float) - np.asarray(pose[:2])) @ _rot(pose[2])  # [N, 2]


def _to_world(local: np.ndarray, pose) -> np.ndarray:
    """Block-frame points ``[N, 2]`` of ``pose`` -> world."""
    return np.asarray(local, dtype=float) @ _rot(pose[2]).T + np.asarray(pose[:2])  # [N, 2]


def _t_distance(local: np.ndarray) -> np.ndarray:
    """Distance from block-frame points ``[N, 2]`` to the T (0 inside)."""
    x, y = local[:, None, 0], local[:, None, 1]  # [N, 1]
    dx = np.maximum(np.maximum(_RECTS[:, 0] - x, x - _RECTS[:, 1]), 0.0)  # [N, 2 rects]
    dy = np.maximum(np.maximum(_RECTS[:, 2] - y, y - _RECTS[:, 3]), 0.0)
    return np.hypot(dx, dy).min(axis=1)


def _t_closest(local: np.ndarray) -> np.ndarray:
    """Closest point of the T to one block-frame point ``[2]``."""
    cands = np.stack([np.clip(local, r[[0, 2]], r[[1, 3]]) for r in _RECTS])  # [2, 2]
    return cands[np.argmin(np.linalg.norm(cands - local, axis=1))]


def _outline_point(s: np.ndarray):
    """Points and outward normals at perimeter positions ``s`` (block frame)."""
    a, b = _OUTLINE, np.roll(_OUTLINE, -1, axis=0)
    lengths = np.linalg.norm(b - a, axis=1)
    ends = np.cumsum(lengths)
    s = np.mod(s, ends[-1])
    edge = np.searchsorted(ends, s, side="right").clip(max=len(a) - 1)
    frac = (s - (ends[edge] - lengths[edge])) / lengths[edge]
    tangent = (b - a)[edge] / lengths[edge, None]
    points = a[edge] + tangent * (frac * lengths[edge])[:, None]
    normals = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    return points, normals, ends[-1]


# ----------------------------------------------------------------------------- expert
class PushTExpert:
    """Sampling planner over push primitives, simulated on a private PushT instance.

    Args:
        seed: seed of the candidate sampler; :meth:`reset` reseeds it, so an episode's actions
            depend only on its initial state.
        n_candidates: push primitives sampled per plan, each simulated with the agent placed at
            its contact point.
        n_refine: extra candidates sampled around the best ones (a second, local round).
        n_verify: best reachable candidates simulated in full (approach path included) from the
            true state; the best of these is executed.
        push_step: distance (px) the target moves per control step while pushing.
        approach_step: distance (px) the target moves per control step along the approach path.
        clearance: extra margin (px) kept between the agent's disc and the T while approaching.
        max_push: longest push sampled (px beyond the contact).
        step_cost: penalty per control step (px of RMS keypoint error) when ranking plans.
        deviation_tol: replan when the observed block pose leaves the simulated one by this (px).

    Example:
        >>> from gym_pusht.envs.pusht import PushTEnv
        >>> env = PushTEnv(obs_type="state"); _ = env.reset(seed=100_000)
        >>> expert = PushTExpert(seed=0); expert.reset(env)
        >>> action = expert.act(env)
        >>> action.shape, bool(((0 <= action) & (action <= 512)).all())
        ((2,), True)
    """

    def __init__(
        self,
        seed: int = 0,
        n_candidates: int = 96,
        n_refine: int = 48,
        n_verify: int = 6,
        push_step: float = 12.0,
        approach_step: float = 25.0,
        clearance: float = 8.0,
        max_push: float = 120.0,
        step_cost: float = 0.02,
        deviation_tol: float = 0.5,
    ):
        for name, value in dict(n_candidates=n_candidates, n_verify=n_verify).items():
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        for name, value in dict(push_step=push_step, approach_step=approach_step, max_push=max_push).items():
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        if n_refine < 0 or clearance < 0 or step_cost < 0 or deviation_tol < 0:
            raise ValueError(
                f"n_refine, clearance, step_cost and deviation_tol must be >= 0, got "
                f"{n_refine}, {clearance}, {step_cost}, {deviation_tol}"
            )
        self.seed = seed
        self.n_candidates, self.n_refine, self.n_verify = n_candidates, n_refine, n_verify
        self.push_step, self.approach_step = push_step, approach_step
        self.clearance, self.max_push = clearance, max_push
        self.step_cost, self.deviation_tol = step_cost, deviation_tol
        self._sim = PushTEnv(obs_type="state")
        self._sim.reset(seed=0)
        self.reset()

    # ------------------------------------------------------------------ public API
    def reset(self, sim_state_or_env=None) -> None:
        """Forget the current plan, rebuild the private simulator and reseed the sampler.

        Args:
            sim_state_or_env: the env about to be acted in (its goal pose is copied), a 10-float
                state from :func:`get_sim_state`, or None.
        """
        self._rng = np.random.default_rng(self.seed)
        self._sim._setup()  # a fresh pymunk space: no contact caches from earlier episodes
        if sim_state_or_env is not None and not isinstance(sim_state_or_env, (np.ndarray, list, tuple)):
            self._sim.goal_pose = np.array(_unwrap(sim_state_or_env).goal_pose, dtype=np.float64)
        elif sim_state_or_env is not None:
            set_sim_state(self._sim, sim_state_or_env)
        self._plan_actions: list[np.ndarray] = []
        self._plan_states: list[np.ndarray] = []
        self._expected: np.ndarray | None = None
        self.n_plans = 0

    def act(self, env) -> np.ndarray:
        """The next target position ``[2]`` (float64, in [0, 512]) for the env's current state.

        Args:
            env: the gym_pusht ``PushTEnv`` (or wrapper) being acted in; only read.
        """
        base = _unwrap(env)
        state = get_sim_state(base)
        if not np.array_equal(self._sim.goal_pose, base.goal_pose):
            self._sim.goal_pose = np.array(base.goal_pose, dtype=np.float64)
            self._plan_actions = []
        if self._expected is not None and self._deviates(state, self._expected):
            self._plan_actions = []
        if not self._plan_actions:
            self._plan_actions, self._plan_states = self._plan(state)
            self.n_plans += 1
        self._expected = self._plan_states.pop(0)
        return self._plan_actions.pop(0)

    # ------------------------------------------------------------------ simulation
    def _deviates(self, state: np.ndarray, expected: np.ndarray) -> bool:
        block_err = np.abs(state[4:6] - expected[4:6]).max()
        angle_err = abs(state[6] - expected[6]) * 60.0  # radians -> px at the T's tips
        agent_err = np.abs(state[:2] - expected[:2]).max()
        return max(block_err, angle_err) > self.deviation_tol or agent_err > 4 * self.deviation_tol + 1

    def _rollout(self, state: np.ndarray, targets: np.ndarray, record: bool = False,
                 check_success: bool = False):
        """Simulate target positions ``[K, 2]`` from ``state``.

        Returns the final block pose, the number of steps until success (K if none) and, with
        ``record``, the state after each step.
        """
        sim = self._sim
        set_sim_state(sim, state)
        agent, block, space = sim.agent, sim.block, sim.space
        k_p, k_v, dt = sim.k_p, sim.k_v, sim.dt
        n_sub = int(1 / (sim.dt * sim.control_hz))
        vx, vy = float(state[2]), float(state[3])
        states = []
        goal_kp = block_keypoints(sim.goal_pose)
        for k, (tx, ty) in enumerate(targets):
            for _ in range(n_sub):  # same PD law as PushTEnv.step
                px, py = agent.position
                vx += (k_p * (tx - px) - k_v * vx) * dt
                vy += (k_p * (ty - py) - k_v * vy) * dt
                agent.velocity = (vx, vy)
                space.step(dt)
            if record:
                states.append(get_sim_state(sim))
            if check_success:
                pose = (*block.position, block.angle)
                near = np.abs(block_keypoints(pose) - goal_kp).max() < 8.0  # coverage is slow: gate it
                if near and sim._get_coverage() > SUCCESS_COVERAGE:
                    return np.array(pose), k + 1, states
        return np.array((*block.position, block.angle)), len(targets), states

    def _error(self, pose) -> float:
        """RMS distance (px) between block keypoints and goal keypoints."""
        d = block_keypoints(pose) - block_keypoints(self._sim.goal_pose)
        return float(np.sqrt((d**2).sum(axis=1).mean()))

    # ------------------------------------------------------------------ candidates
    def _sample(self, n: int, around: np.ndarray | None = None) -> np.ndarray:
        """Candidates ``[n, 3]`` = (perimeter position, direction offset, push length)."""
        rng = self._rng
        if around is None:
            perimeter = _outline_point(np.zeros(1))[2]
            s = rng.uniform(0.0, perimeter, n)
            dev = rng.uniform(-0.6, 0.6, n)
            length = np.exp(rng.uniform(math.log(2.0), math.log(self.max_push), n))
        else:
            base = around[rng.integers(len(around), size=n)]
            s = base[:, 0] + rng.normal(0.0, 4.0, n)
            dev = np.clip(base[:, 1] + rng.normal(0.0, 0.1, n), -0.8, 0.8)
            length = np.clip(base[:, 2] * np.exp(rng.normal(0.0, 0.3, n)), 1.0, self.max_push)
        return np.stack([s, dev, length], axis=1)

    def _primitive(self, cand: np.ndarray, pose) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """World contact-side start, pre-contact point and push targets of a candidate, or None."""
        p, n, _ = _outline_point(cand[None, 0])
        p, n = p[0], n[0]
        gap = 1.0
        start = p + n * (AGENT_RADIUS + gap)
        pre = p + n * (AGENT_RADIUS + self.clearance + 2.0)
        d_start, d_pre = _t_distance(np.stack([start, pre]))
        if d_start < AGENT_RADIUS + gap - 1e-6 or d_pre < AGENT_RADIUS + self.clearance:
            return None  # the disc does not fit there (next to a concave corner)
        c, s = math.cos(cand[1]), math.sin(cand[1])
        d = -np.array([c * n[0] - s * n[1], s * n[0] + c * n[1]])
        travel = gap + cand[2]
        n_steps = max(1, math.ceil(travel / self.push_step))
        dist = np.minimum(np.arange(1, n_steps + 2) * self.push_step, travel)  # one hold step
        local = np.concatenate([start[None], pre[None], start + dist[:, None] * d])
        world = _to_world(local, pose)
        if (world[:2] < ARENA_LOW).any() or (world[:2] > ARENA_HIGH).any():
            return None
        return world[0], world[1], np.clip(world[2:], 0.0, 512.0)

    # ------------------------------------------------------------------ approach path
    def _approach(self, agent_xy: np.ndarray, pre: np.ndarray, start: np.ndarray, pose) -> np.ndarray | None:
        """Targets ``[K, 2]`` from the agent to the contact start, around the T, or None."""
        radius = AGENT_RADIUS + self.clearance
        local_agent = _to_local(agent_xy[None], pose)[0]
        waypoints = [agent_xy]
        if _t_distance(local_agent[None])[0] < radius:  # in contact: back off along the normal first
            closest = _t_closest(local_agent)
            away = local_agent - closest
            norm = np.linalg.norm(away)
            away = away / norm if norm > 1e-6 else local_agent / max(np.linalg.norm(local_agent), 1e-6)
            for extra in (1.0, 8.0, 20.0):
                out = closest + away * (radius + extra)
                out_w = np.clip(_to_world(out[None], pose)[0], ARENA_LOW, ARENA_HIGH)
                if _t_distance(_to_local(out_w[None], pose))[0] >= radius:
                    break
            else:
                return None
            waypoints.append(out_w)
        path = self._shortest_path(waypoints[-1], pre, pose, radius + 1.0)
        if path is None:
            return None
        waypoints += path[1:] + [start]
        return self._resample(np.array(waypoints))

    def _shortest_path(self, a: np.ndarray, b: np.ndarray, pose, radius: float) -> list | None:
        """Shortest polyline a -> b keeping ``radius - 1`` from the T (visibility graph on its corners)."""
        corners = []
        for i in range(len(_OUTLINE)):
            prev, nxt = _OUTLINE[i - 1], _OUTLINE[(i + 1) % len(_OUTLINE)]
            n1 = np.array([(_OUTLINE[i] - prev)[1], -(_OUTLINE[i] - prev)[0]])
            n2 = np.array([(nxt - _OUTLINE[i])[1], -(nxt - _OUTLINE[i])[0]])
            n1, n2 = n1 / np.linalg.norm(n1), n2 / np.linalg.norm(n2)
            # the sum of the two edge normals points away from the T at convex and concave corners
            corners.append(_OUTLINE[i] + (n1 + n2) * (radius + 1.0))
        corners_w = _to_world(np.array(corners), pose)
        inside = ((corners_w >= ARENA_LOW) & (corners_w <= ARENA_HIGH)).all(axis=1)
        nodes = [a, b] + [c for c, ok in zip(corners_w, inside) if ok]
        n = len(nodes)
        local = _to_local(np.array(nodes), pose)
        dist = [math.inf] * n
        prev = [-1] * n
        dist[0] = 0.0
        heap = [(0.0, 0)]
        done = [False] * n
        while heap:
            d, i = heapq.heappop(heap)
            if done[i]:
                continue
            done[i] = True
            if i == 1:
                break
            for j in range(n):
                if done[j] or j == i:
                    continue
                nd = d + float(np.linalg.norm(nodes[i] - nodes[j]))
                if nd < dist[j] and self._segment_free(local[i], local[j], radius - 1.0):
                    dist[j], prev[j] = nd, i
                    heapq.heappush(heap, (nd, j))
        if not done[1]:
            return None
        path, i = [], 1
        while i != -1:
            path.append(nodes[i])
            i = prev[i]
        return path[::-1]

    @staticmethod
    def _segment_free(a: np.ndarray, b: np.ndarray, radius: float) -> bool:
        n = max(2, int(np.linalg.norm(b - a) / 2.0) + 1)
        pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        return bool(_t_distance(pts).min() >= radius)

    def _resample(self, waypoints: np.ndarray) -> np.ndarray:
        """Targets every ``approach_step`` px along a polyline, ending on its last point."""
        seg = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
        total = seg.sum()
        if total < 1e-9:
            return waypoints[-1:].copy()
        n = max(1, math.ceil(total / self.approach_step))
        along = np.linspace(0.0, total, n + 1)[1:]
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        x = np.interp(along, cum, waypoints[:, 0])
        y = np.interp(along, cum, waypoints[:, 1])
        return np.stack([x, y], axis=1)

    # ------------------------------------------------------------------ planning
    def _plan(self, state: np.ndarray) -> tuple[list, list]:
        pose = state[4:7]
        current = self._error(pose)

        def evaluate(cands):
            out = []
            for cand in cands:
                prim = self._primitive(cand, pose)
                if prim is None:
                    continue
                start, pre, push = prim
                s0 = state.copy()
                s0[0:2], s0[2:4] = start, 0.0
                final, _, _ = self._rollout(s0, push)
                out.append((self._error(final), cand, prim))
            return out

        scored = evaluate(self._sample(self.n_candidates))
        scored.sort(key=lambda x: x[0])
        if self.n_refine and scored:
            elite = np.array([c for _, c, _ in scored[: max(1, self.n_verify)]])
            scored += evaluate(self._sample(self.n_refine, around=elite))
            scored.sort(key=lambda x: x[0])

        best, n_verified = None, 0
        for _, cand, (start, pre, push) in scored:
            if n_verified == self.n_verify:
                break
            approach = self._approach(state[:2], pre, start, pose)
            if approach is None:
                continue  # no collision-free way to that contact: try the next candidate
            n_verified += 1
            targets = np.concatenate([approach, push])
            final, n_used, states = self._rollout(state, targets, record=True, check_success=True)
            if n_used < len(targets):  # success on the way: stop there
                score = -1e9 + n_used
            else:
                score = self._error(final) + self.step_cost * len(targets)
            if best is None or score < best[0]:
                best = (score, targets[:n_used], states[:n_used])
            if score < -1e8:
                break
        if best is None or best[0] - self.step_cost * len(best[1]) >= current:
            return self._fallback(state)
        return list(best[1]), list(best[2])

    def _fallback(self, state: np.ndarray) -> tuple[list, list]:
        """No useful push found: step towards the arena centre, away from the block."""
        pose = state[4:7]
        agent = state[:2]
        away = agent - pose[:2]
        away = away / max(np.linalg.norm(away), 1e-6)
        target = np.clip(agent + 20.0 * away + self._rng.normal(0.0, 10.0, 2), ARENA_LOW, ARENA_HIGH)
        _, _, states = self._rollout(state, target[None], record=True)
        return [target], states


# ----------------------------------------------------------------------------- episodes
def run_expert_episode(seed: int, max_steps: int = 300, expert: PushTExpert | None = None) -> dict:
    """Run the expert for one episode of a fresh ``PushTEnv(obs_type="state")`` reset with ``seed``.

    Replaying ``seed`` and the returned actions in a fresh env reproduces the episode bit for bit
    (the pymunk states; the shapely coverage may differ in its last bit between env instances),
    so demonstrations can be planned on state and re-rendered through a pixel env.

    Args:
        seed: env reset seed; demonstrations should use seeds >= :data:`DEMO_SEED_OFFSET`.
        max_steps: step limit (300 in the PushT benchmark).
        expert: the expert to use (reset here); a fresh ``PushTExpert()`` when None.

    Returns:
        dict with ``actions`` [T, 2] float64, ``states`` [T + 1, 5] (the env's state observations,
        reset included), ``sim_states`` [T + 1, 10], ``coverage`` (list of T floats), ``success``
        (coverage > 0.95 reached), ``steps`` (T) and ``seconds`` (wall time).

    Example:
        >>> out = run_expert_episode(100_001)
        >>> out["states"].shape[0] == out["steps"] + 1
        True
    """
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    t0 = time.perf_counter()
    expert = expert if expert is not None else PushTExpert()
    env = PushTEnv(obs_type="state")
    obs, _ = env.reset(seed=int(seed))
    expert.reset(env)
    actions, states, sim_states, coverage = [], [obs], [get_sim_state(env)], []
    success = False
    for _ in range(max_steps):
        action = expert.act(env)
        obs, _, terminated, truncated, info = env.step(action)
        actions.append(action)
        states.append(obs)
        sim_states.append(get_sim_state(env))
        coverage.append(float(info["coverage"]))
        if terminated or truncated:
            success = bool(info["is_success"])
            break
    env.close()
    return dict(
        actions=np.array(actions, dtype=np.float64).reshape(-1, 2),
        states=np.array(states),
        sim_states=np.array(sim_states),
        coverage=coverage,
        success=success,
        steps=len(actions),
        seconds=time.perf_counter() - t0,
    )
