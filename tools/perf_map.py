"""Name quorumstereo's numba functions in ``perf`` profiles.

``perf`` sees numba's compiled code as anonymous memory. Call :func:`write_perf_map` at the
end of a profiled run: it writes ``/tmp/perf-<pid>.map`` (the format ``perf report`` reads for
JIT code) with the address, size and ``module.function`` name of every compiled function of
the loaded quorumstereo modules, and keeps each library's object file, so that the
instructions can be disassembled (``objdump -d``) and matched with ``perf script -F ip``.

The object code is kept only for functions compiled in this process, not for those loaded
from numba's cache: run with an empty cache, for example::

    NUMBA_CACHE_DIR=$(mktemp -d) .venv/bin/python my_loop.py &   # calls write_perf_map() last
    perf record -F 4000 -p $! -o perf.data -- sleep 20
    perf report -i perf.data --no-children --sort sym

Functions inlined into their callers (``inline="always"``) have no symbol of their own.
Needs ``nm`` and ``c++filt`` (binutils).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys


def write_perf_map(objects_dir: str | None = None) -> str:
    """Write the perf map of this process; returns its path. ``objects_dir``: where to keep
    the object files (``<dir>/lib<k>.o`` and ``<dir>/index.txt`` with each function's file,
    symbol, offset in it, address and name)."""
    from numba.core.registry import CPUDispatcher

    keep = objects_dir is not None
    if keep:
        os.makedirs(objects_dir, exist_ok=True)
    seen: set[int] = set()
    lines, index = [], []
    for mod_name, mod in list(sys.modules.items()):
        if not mod_name.startswith("quorumstereo") or mod is None:
            continue
        for obj in list(vars(mod).values()):
            if not isinstance(obj, CPUDispatcher):
                continue
            for overload in obj.overloads.values():
                lib = overload.library
                if id(lib) in seen:
                    continue
                seen.add(id(lib))
                try:
                    elf = lib._get_compiled_object()
                except (RuntimeError, ValueError):  # loaded from the cache: no object code kept
                    continue
                path = os.path.join(objects_dir or "/tmp", f"lib{len(seen)}-{os.getpid()}.o")
                with open(path, "wb") as f:
                    f.write(elf)
                symbols = subprocess.run(["nm", "-S", "--defined-only", path], capture_output=True,
                                         text=True).stdout
                if not keep:
                    os.unlink(path)
                for row in symbols.splitlines():
                    parts = row.split()
                    if len(parts) != 4 or parts[2] not in "tT":
                        continue
                    offset, size, _, sym = parts
                    addr = lib.get_pointer_to_function(sym)
                    if not addr:
                        continue
                    plain = subprocess.run(["c++filt", sym], capture_output=True, text=True).stdout.strip()
                    m = re.search(r"quorumstereo::(\w+)::(\w+)", plain)
                    name = f"{m.group(1)}.{m.group(2)}" if m else plain[:80]
                    lines.append(f"{addr:x} {int(size, 16):x} {name}\n")
                    index.append(f"{path} {sym} {offset} {addr:x} {name}\n")
    out = f"/tmp/perf-{os.getpid()}.map"
    with open(out, "w") as f:
        f.writelines(lines)
    if keep:
        with open(os.path.join(objects_dir, "index.txt"), "w") as f:
            f.writelines(index)
    return out
