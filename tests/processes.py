"""Process-group helpers for tests that kill or interrupt real commands."""

from __future__ import annotations

from pathlib import Path


def live_members(group: int) -> list[int]:
    """Processes of a process group that are not zombies (from /proc)."""
    members = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == group and fields[0] != "Z":
            members.append(int(stat.parent.name))
    return members
