#!/usr/bin/env python3
"""The import contracts of DESIGN §2, derived from the package tree and checked by import-linter.

Nothing here lists drivers or plugins by hand: the script walks the tree and the entry points
in ``pyproject.toml`` and builds import-linter contracts from what it finds, so a new driver or
plugin is covered the moment it exists:

* the core (``emobot``) never imports ``drivers`` or ``plugins``; ``drivers`` and ``plugins``
  never import each other;
* **drivers never import each other**: every subpackage of ``drivers/`` that hosts an
  ``emobot.drivers`` entry point is a driver, and the drivers are mutually independent; a
  subpackage without one (``drivers/ros``, the rosbridge transport) is a shared library that
  drivers may import and that imports no driver;
* **plugins never import each other**: every subpackage of ``plugins/`` is independent;
* **core layers one way**: ``[tool.emobot.imports] core_layers`` in ``pyproject.toml``, highest
  first (``a | b``: independent siblings; ``a : b``: siblings that may import each other). Every
  module and subpackage of ``emobot`` must be placed in exactly one layer — a new one fails here
  until someone decides where it belongs;
* torch, d3rlpy and ray stay inside ``emobot.learning`` (no other module imports them
  directly);
* **no cycles anywhere**: ``acyclic_siblings`` over the three root packages, at every depth (a
  cycle between any two modules is a cycle between siblings of their lowest common package);
  function-level imports count.

Usage: ``python .ci/import_contracts.py [--root DIR] [--print]``. ``--root`` checks another
copy of the tree (the tests plant violations in a temporary copy); ``--print`` shows the
generated import-linter configuration. Exit status 0 when every contract holds, 1 when one is
broken, 2 when the tree or the layers setting is unusable. Run by ``.ci/run``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
ROOTS = ("emobot", "drivers", "plugins")
HEAVY = ("torch", "d3rlpy", "ray")


class TreeError(Exception):
    """The tree or its ``[tool.emobot.imports]`` setting cannot give contracts."""


def subpackages(root: Path, package: str) -> list[str]:
    """``package.x`` for every folder ``x`` of ``root/package`` with an ``__init__.py``."""
    base = root / package
    return sorted(
        f"{package}.{p.name}"
        for p in base.iterdir()
        if p.is_dir() and (p / "__init__.py").is_file() and not p.name.startswith(("_", "."))
    )


def children(root: Path, package: str) -> list[str]:
    """Every module and subpackage directly inside ``root/package``."""
    base = root / package
    names = {f"{package}.{p.stem}" for p in base.glob("*.py") if p.stem != "__init__"}
    names |= set(subpackages(root, package))
    return sorted(names)


def entry_point_packages(pyproject: dict[str, Any], group: str, package: str) -> set[str]:
    """The subpackages of ``package`` that host an entry point of ``group``."""
    eps = pyproject.get("project", {}).get("entry-points", {}).get(group, {})
    out = set()
    for target in eps.values():
        module = str(target).split(":", 1)[0].strip()
        parts = module.split(".")
        if len(parts) >= 2 and parts[0] == package:
            out.add(".".join(parts[:2]))
    return out


def core_layers(pyproject: dict[str, Any], root: Path) -> list[str]:
    """The configured layers, each name checked against the tree (placed once, all placed)."""
    layers = pyproject.get("tool", {}).get("emobot", {}).get("imports", {}).get("core_layers")
    if not isinstance(layers, list) or not all(isinstance(x, str) for x in layers):
        raise TreeError("pyproject.toml: [tool.emobot.imports] core_layers must be a list of "
                        "strings, highest layer first (e.g. 'cli', 'learning | doctor', ...)")
    placed: list[str] = []
    for layer in layers:
        placed += [n.strip() for n in layer.replace("|", ":").split(":") if n.strip()]
    tree = {c.split(".", 1)[1] for c in children(root, "emobot")}
    twice = sorted({n for n in placed if placed.count(n) > 1})
    unknown = sorted(set(placed) - tree)
    missing = sorted(tree - set(placed))
    problems = []
    if twice:
        problems.append(f"placed twice: {', '.join(twice)}")
    if unknown:
        problems.append(f"not in emobot/: {', '.join(unknown)}")
    if missing:
        problems.append(f"not placed in any layer: {', '.join('emobot.' + m for m in missing)}")
    if problems:
        raise TreeError("pyproject.toml [tool.emobot.imports] core_layers: " + "; ".join(problems))
    return layers


def contracts(root: Path) -> str:
    """The import-linter configuration (INI) for the tree at ``root``."""
    pyproject = tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))
    for name in ROOTS:
        if not (root / name / "__init__.py").is_file():
            raise TreeError(f"{root / name} is not a package")
    drivers_all = subpackages(root, "drivers")
    drivers = sorted(entry_point_packages(pyproject, "emobot.drivers", "drivers")
                     & set(drivers_all))
    shared = sorted(set(drivers_all) - set(drivers))
    plugins = subpackages(root, "plugins")
    layers = core_layers(pyproject, root)
    heavy_free = [c for c in children(root, "emobot") if c != "emobot.learning"]

    def block(key: str, name: str, kind: str, **fields: list[str] | str) -> str:
        lines = [f"[importlinter:contract:{key}]", f"name = {name}", f"type = {kind}"]
        for field, value in fields.items():
            if isinstance(value, list):
                lines.append(f"{field} =")
                lines += [f"    {v}" for v in value]
            else:
                lines.append(f"{field} = {value}")
        return "\n".join(lines)

    out = [
        "[importlinter]\nroot_packages =\n" + "".join(f"    {r}\n" for r in ROOTS)
        + "include_external_packages = True",
        block("core", "the core never imports drivers or plugins", "forbidden",
              source_modules=["emobot"], forbidden_modules=["drivers", "plugins"]),
        block("sides", "drivers and plugins never import each other", "independence",
              modules=["drivers", "plugins"]),
        block("plugins", "plugins never import other plugins", "independence", modules=plugins),
        block("layers", "core layers, one way (core_layers in pyproject.toml)", "layers",
              containers=["emobot"], layers=layers),
        block("heavy", "torch, d3rlpy and ray stay inside emobot.learning", "forbidden",
              source_modules=[*heavy_free, "drivers", "plugins"], forbidden_modules=list(HEAVY),
              allow_indirect_imports="True"),
        block("acyclic", "no import cycles anywhere", "acyclic_siblings",
              ancestors=list(ROOTS)),
    ]
    if len(drivers) >= 2:
        out.insert(3, block("drivers", "drivers never import each other", "independence",
                            modules=drivers))
    if shared and drivers:
        out.insert(4, block("shared", "shared driver libraries import no driver", "forbidden",
                            source_modules=shared, forbidden_modules=drivers))
    return "\n\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=REPO, help="the tree to check")
    parser.add_argument("--print", action="store_true", help="print the generated contracts")
    args = parser.parse_args(argv)
    root = args.root.resolve()
    try:
        config = contracts(root)
    except (TreeError, OSError, tomllib.TOMLDecodeError) as err:
        print(f"import contracts: {err}", file=sys.stderr)
        return 2
    if args.print:
        print(config)
    exe = Path(sys.executable).with_name("lint-imports")
    with tempfile.TemporaryDirectory(prefix="emobot-imports-") as tmp:
        path = Path(tmp) / "importlinter.ini"
        path.write_text(config, encoding="utf-8")
        # The tree at --root comes first on the path, before the editable install's finder.
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(root), *filter(None, [os.environ.get("PYTHONPATH")])])}
        proc = subprocess.run([str(exe), "--config", str(path), "--no-cache"], cwd=root,
                              env=env, check=False)
    return 0 if proc.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
