"""The daemon's states and the explicit transition table (the same table is in daemon/STATES.md).

One owner thread (daemon/service.py) calls ``StateMachine.transition`` and ``set_phase``; any
thread may read ``snapshot()``. Every transition is logged (stderr -> journald) and handed to the
listeners (sd_notify STATUS, the persisted state). An illegal transition raises
``IllegalTransitionError``: it is a bug in the daemon, never silently accepted.
"""
from __future__ import annotations

import enum
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Final

from .errors import DaemonError

log = logging.getLogger(__name__)


class DaemonState(enum.Enum):
    STARTING = "starting"
    IDLE = "idle"
    CAPTURING_REFERENCE = "capturing_reference"
    INSPECTING = "inspecting"
    FAULT = "fault"
    STOPPING = "stopping"


class InspectionPhase(enum.Enum):
    """Sub-phases of INSPECTING, in the order the procedure goes through them."""

    INITIALIZATION = "initialization"
    ITERATING = "iterating"


S = DaemonState
P = InspectionPhase

# state -> states it may go to. STOPPING is terminal.
TRANSITIONS: Final[Mapping[DaemonState, frozenset[DaemonState]]] = {
    S.STARTING: frozenset({S.IDLE, S.FAULT, S.STOPPING}),
    S.IDLE: frozenset({S.CAPTURING_REFERENCE, S.INSPECTING, S.FAULT, S.STOPPING}),
    S.CAPTURING_REFERENCE: frozenset({S.IDLE, S.FAULT, S.STOPPING}),
    S.INSPECTING: frozenset({S.IDLE, S.FAULT, S.STOPPING}),
    S.FAULT: frozenset({S.IDLE, S.STOPPING}),          # IDLE only through `acr clear-fault`
    S.STOPPING: frozenset(),
}

# phase -> phases that may follow, inside one INSPECTING state. None = just entered INSPECTING.
# Initialization may be skipped (5pt-ACR has no initialization). The inspection has no approach
# move and no separate final capture (the last iteration's image is the final one): no phases.
PHASE_TRANSITIONS: Final[Mapping[InspectionPhase | None, frozenset[InspectionPhase]]] = {
    None: frozenset({P.INITIALIZATION, P.ITERATING}),
    P.INITIALIZATION: frozenset({P.ITERATING}),
    P.ITERATING: frozenset(),
}

# The procedure's phase names (daemon/observer.py) -> our phases; 'reference' is the phase of
# CAPTURING_REFERENCE and 'changes' (the change map after the loop) stays in ITERATING.
OBSERVER_PHASES: Final[Mapping[str, InspectionPhase]] = {
    "initialization": P.INITIALIZATION,
    "iterating": P.ITERATING,
}

HISTORY_LENGTH: Final = 50     # transitions kept for `acr status` (bounded: the daemon runs for months)


class IllegalTransitionError(DaemonError):
    """A transition that is not in the table was requested (a daemon bug)."""


@dataclass(frozen=True)
class Transition:
    at: float                      # unix time
    source: str                    # "state" or "state/phase"
    target: str
    reason: str

    def to_json(self) -> dict:
        return {"at": self.at, "from": self.source, "to": self.target, "reason": self.reason}


@dataclass(frozen=True)
class StateSnapshot:
    state: DaemonState
    phase: InspectionPhase | None
    since: float
    reason: str
    transitions: tuple[Transition, ...]


def _label(state: DaemonState, phase: InspectionPhase | None) -> str:
    return state.value if phase is None else f"{state.value}/{phase.value}"


class StateMachine:
    """The table above, enforced. Listeners get every Transition (on the owner thread)."""

    def __init__(self, listeners: tuple[Callable[[Transition, "StateMachine"], None], ...] = ()) -> None:
        self._lock = threading.Lock()          # guards the fields read by snapshot()
        self._state = DaemonState.STARTING
        self._phase: InspectionPhase | None = None
        self._since = time.time()
        self._reason = "daemon start"
        self._history: deque[Transition] = deque(maxlen=HISTORY_LENGTH)
        self._listeners = tuple(listeners)

    @property
    def state(self) -> DaemonState:
        return self._state

    @property
    def phase(self) -> InspectionPhase | None:
        return self._phase

    def can(self, target: DaemonState) -> bool:
        return target in TRANSITIONS[self._state]

    def transition(self, target: DaemonState, reason: str) -> Transition:
        """Go to ``target`` (leaving any phase); IllegalTransitionError if not in the table."""
        if target not in TRANSITIONS[self._state]:
            raise IllegalTransitionError(
                f"illegal transition {self._state.value} -> {target.value} ({reason})"
            )
        return self._record(target, None, reason)

    def set_phase(self, phase: InspectionPhase, reason: str = "") -> Transition | None:
        """Enter an INSPECTING sub-phase; repeating the current phase is a no-op (returns None)."""
        if self._state is not DaemonState.INSPECTING:
            raise IllegalTransitionError(f"phase {phase.value} outside inspecting (state {self._state.value})")
        if phase is self._phase:
            return None
        if phase not in PHASE_TRANSITIONS[self._phase]:
            raise IllegalTransitionError(
                f"illegal phase change {_label(self._state, self._phase)} -> {phase.value}"
            )
        return self._record(self._state, phase, reason or phase.value)

    def _record(self, state: DaemonState, phase: InspectionPhase | None, reason: str) -> Transition:
        now = time.time()
        tr = Transition(now, _label(self._state, self._phase), _label(state, phase), reason)
        with self._lock:
            self._state, self._phase, self._since, self._reason = state, phase, now, reason
            self._history.append(tr)
        log.info("state %s -> %s: %s", tr.source, tr.target, reason)
        for listener in self._listeners:
            try:
                listener(tr, self)
            except Exception:  # a listener (sd_notify, persistence) must not undo a transition
                log.exception("state listener failed on %s -> %s", tr.source, tr.target)
        return tr

    def snapshot(self) -> StateSnapshot:
        with self._lock:
            return StateSnapshot(self._state, self._phase, self._since, self._reason, tuple(self._history))


def table_markdown() -> str:
    """The transition table as the markdown rows in daemon/STATES.md (a test compares them)."""
    rows = ["| from | to |", "|---|---|"]
    for src, targets in TRANSITIONS.items():
        rows.append(f"| {src.value} | {', '.join(sorted(t.value for t in targets)) or '(terminal)'} |")
    rows += ["", "| phase | next phases |", "|---|---|"]
    for src, targets in PHASE_TRANSITIONS.items():
        name = "(enter inspecting)" if src is None else src.value
        order = [p.value for p in InspectionPhase if p in targets]
        rows.append(f"| {name} | {', '.join(order) or '(last)'} |")
    return "\n".join(rows)
