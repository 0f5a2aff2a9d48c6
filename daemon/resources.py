"""What the daemon opened at start and its parts share: the rig, the store, the fleet link."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from .fleet.link import FleetLink
from .rig_control import RigCommands
from .watched_rig import WatchedRig

if TYPE_CHECKING:                        # opened by Procedures.open_store (a test's may be its own)
    from .store import ReferenceStore


@dataclass
class Resources:
    """One instance per daemon, written by the owner thread only (at start, at `clear-fault`).
    ``rig`` is None until the rig started (a missing device keeps the daemon up in FAULT)."""

    rig: WatchedRig | None = None
    rig_commands: RigCommands | None = None
    store: ReferenceStore | None = None
    fleet: FleetLink | None = None       # [fleet]: events/artifacts out (never blocks a job)
    is_twin: bool = False                # read by `status` on the I/O threads

    def positions_or(self, fallback: dict[str, float]) -> dict[str, float]:
        """The rig's axis positions now, or ``fallback`` when it cannot say."""
        try:
            assert self.rig is not None
            return dict(self.rig.axis_positions())
        except Exception:
            return dict(fallback)
