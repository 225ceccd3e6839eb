"""Pairing a frame with the signal messages around it: one explicit rule per signal.

A log holds frames and signals (commands, joint states) on their own clocks
and rates, so "the action at frame k" is a choice:

- ``next``: the first message at or after the frame. For teleop and policy
  logs the command is issued in response to the frame, so it comes just after
  it; this is the default for actions.
- ``previous``: the last message at or before the frame (a zero-order hold).
  Applied to commands it pairs a frame with the command issued for the frame
  before, an off-by-one that a BC policy then learns.
- ``nearest``: whichever of the two is closer; the default for states.
- ``interpolate``: linear between the messages just before and just after the
  frame (states sampled faster than frames); at the ends of the signal, the
  nearest message.

A frame is paired only when the message(s) used lie within `tolerance_ns` of
it; otherwise the frame has no value and the source drops it.
"""

from __future__ import annotations

import numpy as np

RULES = ("next", "previous", "nearest", "interpolate")


def check_rule(rule: str, what: str) -> str:
    if rule not in RULES:
        raise ValueError(f"{what}: unknown alignment rule {rule!r}; choose one of {', '.join(RULES)}")
    return rule


def align(
    frame_t: np.ndarray, sig_t: np.ndarray, sig_v: np.ndarray, rule: str, tolerance_ns: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(values (n, d) float64, paired (n,) bool, offset_ns (n,) int64) for frames at `frame_t`.

    `sig_t` (m,) int64 sorted, `sig_v` (m, d). offset is the signed time from
    the frame to the message used (for interpolate, to the nearer of the two);
    it is 0 where a frame is not paired.
    """
    check_rule(rule, "align")
    frame_t = np.asarray(frame_t, np.int64)
    sig_t = np.asarray(sig_t, np.int64)
    sig_v = np.asarray(sig_v, np.float64).reshape(len(sig_t), -1)
    n, m = len(frame_t), len(sig_t)
    if m == 0:
        return np.zeros((n, sig_v.shape[1])), np.zeros(n, bool), np.zeros(n, np.int64)
    after = np.searchsorted(sig_t, frame_t, side="left")  # first message at or after
    before = np.searchsorted(sig_t, frame_t, side="right") - 1  # last message at or before
    has_after, has_before = after < m, before >= 0
    a, b = np.minimum(after, m - 1), np.maximum(before, 0)
    dt_after = np.where(has_after, sig_t[a] - frame_t, np.iinfo(np.int64).max)
    dt_before = np.where(has_before, frame_t - sig_t[b], np.iinfo(np.int64).max)
    if rule == "next":
        pick, ok = a, has_after & (dt_after <= tolerance_ns)
    elif rule == "previous":
        pick, ok = b, has_before & (dt_before <= tolerance_ns)
    else:
        use_after = dt_after < dt_before
        pick = np.where(use_after, a, b)
        ok = np.minimum(dt_after, dt_before) <= tolerance_ns
    values = sig_v[pick].copy()
    offset = sig_t[pick] - frame_t
    if rule == "interpolate":
        inside = has_after & has_before & (dt_after <= tolerance_ns) & (dt_before <= tolerance_ns)
        span = (sig_t[a] - sig_t[b]).astype(np.float64)
        w = np.divide(dt_before, span, out=np.zeros(n), where=inside & (span > 0))
        blend = (1 - w)[:, None] * sig_v[b] + w[:, None] * sig_v[a]
        values = np.where(inside[:, None], blend, values)
    offset = np.where(ok, offset, 0)
    return values, ok, offset


def derive_action(state: np.ndarray, how: str) -> np.ndarray:
    """An action from the state stream (logs without a command topic).

    ``next``: the next frame's state (a position target); ``delta``: the step to
    it. The last frame of an episode holds its own state (delta 0).
    """
    state = np.asarray(state)
    if how not in ("next", "delta"):
        raise ValueError(f"action_from_state: {how!r}; choose 'next' or 'delta'")
    nxt = np.concatenate([state[1:], state[-1:]]) if len(state) else state
    return nxt if how == "next" else nxt - state
