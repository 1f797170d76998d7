"""Fault injection in the deterministic harness: scenarios and the shared result model.

Each scenario runs the simulated match (``esther_stack.match``) on the same seeded launches as a
clean run, injects one fault, and returns a :class:`FaultResult`. ``esther bench faults`` runs
them (and the live, real-process scenarios of ``esther_stack.faults_live``) into a
:class:`FaultReport`.
"""

from __future__ import annotations

from pydantic import BaseModel, Field


class FaultResult(BaseModel):
    """One fault scenario's outcome. Times are seconds; None where a figure does not apply."""

    name: str
    description: str
    trials: int
    success_rate: float | None
    clean_success_rate: float | None
    detect_s: float | None  # fault start to its detection (a health/fault report on the bus)
    stop_s: float | None  # fault start to chair/arm stopped, where it applies
    recover_s: float | None  # fault end to normal operation
    passed: bool
    criteria: str  # the pass rule in words
    notes: str = ""


class FaultReport(BaseModel):
    """Every scenario of one ``esther bench faults`` run."""

    results: list[FaultResult] = Field(default_factory=list)
    seed: int
    scenario: str
    wall_s: float
