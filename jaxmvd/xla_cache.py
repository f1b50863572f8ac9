"""One persistent XLA compilation cache folder per host instruction set and jaxlib.

JAX keys a cache entry by the program, jaxlib, XLA flags and device kind, not by the host CPU,
while an XLA:CPU executable is compiled for the host's instruction set (the entry names its
target, e.g. znver5 with +avx512f). A cache folder that outlives its machine (a /tmp kept
between runs, a shared home, a pool of mixed AVX-512 and AVX2-only hosts) then hands one host
another's executables, and loading those can kill the process (a crashed test worker here).
Keying the folder by the host's CPU flags keeps every entry on the kind of CPU that wrote it.

No JAX import here: the test setup calls this before JAX reads its configuration.
"""

from __future__ import annotations

import hashlib
import platform
from importlib import metadata
from pathlib import Path


def _cpu_flags() -> str:
    """The instruction-set extensions of this host's CPU (Linux: /proc/cpuinfo's flags line)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):  # x86, ARM
                return " ".join(sorted(line.split(":", 1)[1].split()))
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()}"


def host_key(cpu_flags: str | None = None) -> str:
    """A short name for this host's instruction set and jaxlib, e.g. 'jaxlib0.10.2-3f9c2a1b7d0e'."""
    try:
        jaxlib = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        jaxlib = "unknown"
    flags = _cpu_flags() if cpu_flags is None else cpu_flags
    return f"jaxlib{jaxlib}-{hashlib.sha256(flags.encode()).hexdigest()[:12]}"


def host_cache_dir(base: str | Path, cpu_flags: str | None = None) -> str:
    """BASE/HOST_KEY: the compilation cache folder under BASE for this host."""
    return str(Path(base) / host_key(cpu_flags))
