"""Pinning a process to one CPU (for lockstep: the two processes hand over every period)."""

from __future__ import annotations

import os


def pin_to_cpu(cpu: int | None) -> str | None:
    """Pin this process to ``cpu`` (an index into the CPUs it may use). Returns None on
    success or when ``cpu`` is None, else a one-line reason (the caller warns and goes on:
    pinning is an optimisation, never a requirement)."""
    if cpu is None:
        return None
    getaff = getattr(os, "sched_getaffinity", None)
    setaff = getattr(os, "sched_setaffinity", None)
    if getaff is None or setaff is None:
        return "CPU pinning is not supported on this system"
    allowed = sorted(getaff(0))
    if not 0 <= cpu < len(allowed):
        return f"--cpu {cpu}: only {len(allowed)} CPU(s) available"
    try:
        setaff(0, {allowed[cpu]})
    except OSError as exc:
        return f"--cpu {cpu}: {exc.strerror}"
    return None
