"""What the inspection procedure reports while it runs (the recorder, progress output and the
state machine listen). The procedure calls these on its own thread; implementations must be
quick and must not raise (a failing observer is logged and ignored by ``ObserverGroup``)."""
from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

from acr.drivers.rig import Frame
from acr.estimation.depth import ReferenceDepth
from acr.estimation.geometry import Pose
from acr.estimation.types import RelativePose, View

from .records import InspectionResult, IterationRecord, ReferenceData

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class IterationContext:
    """Everything one iteration saw, for the recorder: views carry images, features, planes."""

    record: IterationRecord
    reference: ReferenceData
    cur_view: View
    estimate: RelativePose | None
    depth: ReferenceDepth | None
    # The metric T_cur_ref (X_cur = R X_ref + t, metres) the policy moved by, after its scale
    # refinement; None when the iteration commanded no motion.
    move_pose: Pose | None = None


class InspectionObserver:
    """Base observer: every hook is a no-op; override what you need."""

    def on_phase(self, phase: str, detail: str = "") -> None:
        """Phase names: 'initialization', 'iterating', 'changes' (inspection), 'reference'."""

    def on_frame(self, role: str, frame: Frame) -> None:
        """role: 'reference', 'reference-aux', 'initial', 'init', 'iteration', 'final', and
        'reference-bracket' / 'final-bracket' (a shorter exposure of that view, daemon/inspection.py)."""

    def on_reference(self, reference: ReferenceData) -> None: ...

    def on_iteration(self, ctx: IterationContext) -> None: ...

    def on_result(self, result: InspectionResult) -> None: ...

    def on_changes(self, reference: ReferenceData, final_image, changes) -> None:
        """The change map (estimation.changes.ChangeResult) of the final image, before on_result."""

    def should_abort(self) -> bool:
        return False


class ObserverGroup(InspectionObserver):
    """Fans out to several observers; one failing observer never stops the others."""

    def __init__(self, *observers: InspectionObserver) -> None:
        self.observers = [o for o in observers if o is not None]

    def _each(self, name: str, hook: Callable[[InspectionObserver], object]) -> None:
        """``hook`` called on every observer: a typed call (not a method looked up by ``name``,
        which only names it in the log)."""
        for o in self.observers:
            try:
                hook(o)
            except Exception:  # an observer must never break an inspection
                log.exception("observer %s.%s failed", type(o).__name__, name)

    def on_phase(self, phase: str, detail: str = "") -> None:
        self._each("on_phase", lambda o: o.on_phase(phase, detail))

    def on_frame(self, role: str, frame: Frame) -> None:
        self._each("on_frame", lambda o: o.on_frame(role, frame))

    def on_reference(self, reference: ReferenceData) -> None:
        self._each("on_reference", lambda o: o.on_reference(reference))

    def on_iteration(self, ctx: IterationContext) -> None:
        self._each("on_iteration", lambda o: o.on_iteration(ctx))

    def on_result(self, result: InspectionResult) -> None:
        self._each("on_result", lambda o: o.on_result(result))

    def on_changes(self, reference: ReferenceData, final_image, changes) -> None:
        self._each("on_changes", lambda o: o.on_changes(reference, final_image, changes))

    def should_abort(self) -> bool:
        return any(o.should_abort() for o in self.observers)
