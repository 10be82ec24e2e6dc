"""How much memory the machine has available now: the one probe that the readers' size checks, the
reconstruction's memory budget and the simulation's up-front refusal all ask.

Only the standard library here: the readers (io) and the reconstruction above them import it.
"""

from __future__ import annotations

import os


def available_bytes() -> int | None:
    """``MemAvailable`` of /proc/meminfo in bytes (memory the kernel can hand out without swapping, page cache
    included); where there is no /proc/meminfo, the free physical pages (``sysconf``, a lower bound); None
    where neither can tell."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None
