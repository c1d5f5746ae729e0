"""A scripted force-feedback expert for the wiping task (``awp_rl.envs.contact``).

The expert is a small state machine over 20 Hz steps::

    APPROACH -> SETTLE -> DESCEND -> WIPE (passes along the row, reversing) -> LIFT
    move above   tare the   lower until  admittance on z: z += k (F_n_est - F_target);
    the row      wrist F/T  F_n_est > 1N advance along the row only while F_n_est is in the band

``F_n_est = tare - Fz`` is the pad normal force estimated from the wrist sensor. With
``tare="measure"`` the tare is the hovering reading of this episode (the expert adapts to a
heavier eraser); with ``tare="nominal"`` it is the nominal tool weight (an unadapted expert: under
``mass_scale`` it presses harder by the extra weight). ``force_feedback=False`` gives a
position-only baseline that presses to a fixed depth below the nominal board height; it works on
the nominal board and fails once the board is tilted, which is why the task needs force.

The expert reads ``state``, ``force``, ``wipe_path`` (privileged row ends) and ``coverage`` and
writes ``action``; it keeps per-episode state and resets itself when ``wipe_path`` changes (a new
episode) or when :meth:`ContactExpert.reset` is called.
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from awp_rl.envs.contact import (
    ACTION_HIGH,
    ACTION_LOW,
    FORCE_BAND,
    NOMINAL_CONTACT_Z,
    NOMINAL_TOOL_WEIGHT,
    Z_STIFFNESS,
)

APPROACH, SETTLE, DESCEND, WIPE, LIFT = range(5)


class ContactExpert(TensorDictModuleBase):
    """Force-feedback wiping expert: regulates the pad normal force into the band while wiping.

    Args:
        target_force: pad normal force to regulate to (N), inside ``FORCE_BAND``.
        speed: stroke speed along the row (m per 20 Hz step).
        tare: ``"measure"`` (hovering reading of the episode) or ``"nominal"`` (nominal weight).
        force_feedback: if ``False``, a position-only baseline (fixed pressing depth).
        max_passes: strokes along the row (alternating direction) before lifting.

    The expert keeps its phase, tare and command across steps and starts over when the env shows
    a new wipe path (a new episode's seed); call :meth:`reset` before replaying an episode of the
    same seed, or the replay continues from the previous episode's phase.

    >>> from awp_rl.envs.contact import make_contact_env
    >>> env = make_contact_env(render=False, seed=0)
    >>> td = env.rollout(200, ContactExpert())
    >>> bool(td["next", "is_success"][-1])
    True
    """

    in_keys = ["state", "force", "wipe_path", "coverage"]
    out_keys = ["action"]

    def __init__(
        self,
        target_force: float = 7.0,
        speed: float = 0.002,
        tare: str = "measure",
        force_feedback: bool = True,
        max_passes: int = 3,
    ):
        super().__init__()
        if not FORCE_BAND[0] < target_force < FORCE_BAND[1]:
            raise ValueError(f"target_force must lie inside FORCE_BAND {FORCE_BAND}, got {target_force}")
        if tare not in ("measure", "nominal"):
            raise ValueError(f"tare must be 'measure' or 'nominal', got {tare!r}")
        if speed <= 0 or max_passes < 1:
            raise ValueError(f"need speed > 0 and max_passes >= 1, got {speed}, {max_passes}")
        self.target_force = target_force
        self.speed = speed
        self.tare_mode = tare
        self.force_feedback = force_feedback
        self.max_passes = max_passes
        self.hover = 0.03  # m above the nominal contact height
        self.contact_threshold = 1.0  # N
        self.descend_rate = 0.0015  # m per step
        self.gain = 0.0005  # m per N per step (admittance)
        self.max_dz = 0.002  # m per step
        self.reset()

    def reset(self) -> None:
        """Forget the episode (called automatically when ``wipe_path`` changes)."""
        self._path = None
        self._phase = APPROACH
        self._cmd = None
        self._tare_samples: list[float] = []
        self.tare = NOMINAL_TOOL_WEIGHT
        self._s = 0.0
        self._passes = 0
        self._ends = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims:
            raise ValueError(f"ContactExpert acts on one env; got batch_size {tensordict.batch_size}")

        def last(key):  # the newest observation, also with history ([T, D] -> [D])
            value = tensordict[key]
            return value.reshape(-1, value.shape[-1])[-1].double().numpy()

        state, force, path = last("state"), last("force"), last("wipe_path")
        coverage = float(tensordict["coverage"].reshape(-1)[-1])
        if self._path is None or not np.allclose(path, self._path):
            self.reset()
            self._path = path.copy()
            self._cmd = state.copy()
            a, b = path[:2], path[2:]
            u = (b - a) / np.linalg.norm(b - a)
            self._ends = (a - 0.012 * u, b + 0.012 * u)  # start just before the first mark
        action = self._act(state, force, coverage)
        self._cmd = np.clip(action, ACTION_LOW, ACTION_HIGH)
        return tensordict.set("action", torch.as_tensor(self._cmd, dtype=torch.float32))

    def _act(self, state: np.ndarray, force: np.ndarray, coverage: float) -> np.ndarray:
        cmd = self._cmd.copy()
        f_n = self.tare - force[2]  # pad normal force estimate (N)
        start, end = self._ends
        if self._phase == APPROACH:
            goal = np.array([*start, NOMINAL_CONTACT_Z + self.hover])
            cmd += np.clip(goal - cmd, -0.01, 0.01)
            # z is only checked loosely: a heavier eraser sags below the z target
            if np.all(np.abs(goal[:2] - state[:2]) < 0.003) and abs(goal[2] - state[2]) < 0.015:
                self._phase = SETTLE
        elif self._phase == SETTLE:
            self._tare_samples.append(float(force[2]))
            if len(self._tare_samples) == 3:
                if self.tare_mode == "measure":
                    self.tare = float(np.mean(self._tare_samples))
                self._phase = DESCEND
        elif self._phase == DESCEND:
            if self.force_feedback:
                cmd[2] -= self.descend_rate
                if f_n > self.contact_threshold:
                    self._phase = WIPE
            else:  # press to the depth that gives the target force on the nominal board
                z_press = NOMINAL_CONTACT_Z - (self.target_force - NOMINAL_TOOL_WEIGHT) / Z_STIFFNESS
                cmd[2] = max(cmd[2] - self.descend_rate, z_press)
                if cmd[2] <= z_press:
                    self._phase = WIPE
        elif self._phase == WIPE:
            in_band = FORCE_BAND[0] + 0.5 <= f_n <= FORCE_BAND[1] - 0.5
            if self.force_feedback:
                cmd[2] += np.clip(self.gain * (f_n - self.target_force), -self.max_dz, self.max_dz)
            if in_band or not self.force_feedback:  # wait for the force before moving on
                self._s += self.speed
            length = float(np.linalg.norm(end - start))
            if self._s >= length:
                self._passes += 1
                if coverage >= 1.0 or self._passes >= self.max_passes:
                    self._phase = LIFT
                else:  # stroke back along the row
                    self._ends = start, end = end, start
                    self._s = 0.0
            u = (end - start) / length
            cmd[:2] = start + min(self._s, length) * u
        else:  # LIFT
            cmd[2] += 0.005
        return cmd
