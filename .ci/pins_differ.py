"""Exit 0 when the installed packages match constraints.txt exactly, 1 (listing the differences)
when the newest allowed releases differ from the pinned set."""

from __future__ import annotations

import sys
from importlib import metadata
from pathlib import Path


def _norm(name: str) -> str:
    return name.lower().replace("_", "-").replace(".", "-")


def main(path: str) -> int:
    pins = {}
    for line in Path(path).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line and "==" in line:
            name, version = line.split("==", 1)
            pins[_norm(name)] = version.strip()
    installed = {_norm(d.metadata["Name"]): d.version.split("+")[0] for d in metadata.distributions()
                 if d.metadata["Name"]}
    diff = [f"{n}: pinned {v}, installed {installed.get(n, 'none')}" for n, v in sorted(pins.items())
            if installed.get(n) != v]
    diff += [f"{n}: installed {v}, not pinned" for n, v in sorted(installed.items())
             if n not in pins and n not in ("ppobr", "pip", "setuptools", "wheel")]
    for d in diff:
        print(d)
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "constraints.txt"))
