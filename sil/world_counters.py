"""What the world process counts: its traffic (the summary's top-level counts) and, per input source,
what became of the samples it handed the world."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class WorldCounters:
    """The world's traffic counts, as the summary lists them (same keys, same order)."""

    frames_in: int = 0
    """mav/in samples in which at least one frame parsed (the launcher's "messages received")."""
    frames_out: int = 0
    """Vehicle frames published on the mav/out keys."""
    samples_out: int = 0
    """Samples published on the mav/out and mav/fleet keys."""
    fleet_frames_out: int = 0
    """Frames published on the mav/fleet keys."""
    dropped: int = 0
    """Outgoing vehicle frames lost to the configured drop rate."""
    bad_samples: int = 0
    """mav/in samples on the key of no vehicle of this world."""
    lockstep_timeouts: int = 0
    """Lockstep slots started without every target (the wait of lockstep_timeout_s ran out)."""
    handler_errors: int = 0
    """Samples whose vehicle handler raised (the world went on)."""
    bad_status: int = 0
    """Runtime status samples that opened but are not a runtime's status (wire.messages refused them)
    or are on the key of no vehicle of this world."""
    replan_waits: int = 0
    """Lockstep slots that waited past lockstep_timeout_s for runtimes re-planning after a loss."""
    runtimes_missing_at_start: list[int] = field(default_factory=list)
    """System ids of awaited runtimes not heard before the first slot."""

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class Ledger:
    """What became of the samples one source handed the world: `parsed` (at least one frame parsed;
    `partial` of them had bad bytes too) or rejected, by the cause of the first refused piece."""

    parsed: int = 0
    partial: int = 0
    frames: int = 0
    """Frames in the parsed samples (what reached the vehicles and the .tlog)."""
    rejected: dict[str, int] = field(default_factory=dict)

    def reject(self, cause: str) -> None:
        self.rejected[cause] = self.rejected.get(cause, 0) + 1

    def as_dict(self) -> dict:
        return {
            "parsed": self.parsed,
            "partial": self.partial,
            "frames": self.frames,
            "rejected": dict(sorted(self.rejected.items())),
        }
