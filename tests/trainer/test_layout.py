"""The trainer package's layering (lgrl_trainer/__init__.py): read from every module's imports.

    tools  ->  runs  ->  rl  ->  grounding, planning

A layer imports the layers below it and itself, never one above; grounding and planning import
nothing of each other. Every import counts, lazy ones inside functions and `if TYPE_CHECKING:` ones
too: a lazy import upwards is still a dependency upwards. Any layer may use the top-level
`logging_setup`; none imports `cli` or the `python -m` entry packages kept at their old names.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import lgrl_trainer
from lgrl_trainer.cli import SUBCOMMANDS

PACKAGE = Path(lgrl_trainer.__file__).parent
LAYERS = ("grounding", "planning", "rl", "runs", "tools")
ALLOWED: dict[str, set[str]] = {
    "grounding": {"grounding"},
    "planning": {"planning"},
    "rl": {"grounding", "planning", "rl"},
    "runs": {"grounding", "planning", "rl", "runs"},
    "tools": {"grounding", "planning", "rl", "runs", "tools"},
}
SHARED = {"logging_setup"}  # top-level modules every layer may import
TOP_MODULES = {"__init__.py", "cli.py", "logging_setup.py"}
ENTRY_PACKAGES = {"experiments": "tools.experiments.command", "diagnosis": "tools.diagnosis",
                  "llm_eval": "tools.llm_eval", "demo": "tools.demo"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def trainer_imports(path: Path, name: str | None = None) -> list[tuple[int, str]]:
    """(line, module) of every lgrl_trainer module `path` (module `name`, by default its own) imports,
    anywhere in the file."""
    name = name or module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            if base == "lgrl_trainer":  # `from lgrl_trainer import x`: x is a module or package
                found += [(node.lineno, f"lgrl_trainer.{alias.name}") for alias in node.names]
            else:
                found.append((node.lineno, base))
    return [(line, mod) for line, mod in found if mod.split(".")[0] == "lgrl_trainer"]


def layer_of(module: str) -> str:
    """The first name under lgrl_trainer: a layer, a top-level module or an entry package."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


MODULES = sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def test_the_package_has_the_layers_and_nothing_flat_beside_them() -> None:
    top = {p.name for p in PACKAGE.iterdir() if p.name != "__pycache__"}
    assert top == TOP_MODULES | set(LAYERS) | set(ENTRY_PACKAGES), "a module beside the layers: put it in one"
    for layer in LAYERS:
        init = PACKAGE / layer / "__init__.py"
        doc = ast.get_docstring(ast.parse(init.read_text())) or ""
        assert "Owns:" in doc and "May import:" in doc, f"{init} must say what it owns and what it may import"


@pytest.mark.parametrize("path", [p for p in MODULES if layer_of(module_name(p)) in LAYERS],
                         ids=lambda p: str(p.relative_to(PACKAGE)))
def test_a_layer_imports_only_the_layers_below_it(path: Path) -> None:
    layer = layer_of(module_name(path))
    bad = [f"line {line}: {mod}" for line, mod in trainer_imports(path)
           if layer_of(mod) not in ALLOWED[layer] | SHARED]
    assert not bad, f"{path.relative_to(PACKAGE)} ({layer}) may import {sorted(ALLOWED[layer] | SHARED)}, not: {bad}"


def test_the_entry_packages_only_run_their_tool() -> None:
    for name, target in ENTRY_PACKAGES.items():
        files = {p.name for p in (PACKAGE / name).iterdir() if p.suffix == ".py"}
        assert files == {"__init__.py", "__main__.py"}, f"lgrl_trainer.{name} holds only its entry point"
        main = PACKAGE / name / "__main__.py"
        assert [mod for _, mod in trainer_imports(main)] == [f"lgrl_trainer.{target}"]
        assert len(main.read_text().splitlines()) <= 5


def test_the_shared_module_imports_nothing_of_the_trainer() -> None:
    assert trainer_imports(PACKAGE / "logging_setup.py") == []


def test_every_subcommand_is_a_module_of_runs_or_tools() -> None:
    for name, (module, _) in SUBCOMMANDS.items():
        assert layer_of(module) in ("runs", "tools"), name
        path = PACKAGE.parent.joinpath(*module.split("."))
        assert path.with_suffix(".py").exists() or (path / "__init__.py").exists(), f"{name}: no module or package {path}"


def test_the_checker_sees_lazy_relative_and_package_imports(tmp_path: Path) -> None:
    """The parser itself: an import inside a function, a relative one and `from lgrl_trainer import x`."""
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from lgrl_trainer.runs.train import Trainer\n"
                     "from ..tools import bench\nfrom lgrl_trainer import runs\nimport numpy\n")
    found = {mod for _, mod in trainer_imports(probe, "lgrl_trainer.rl.probe")}
    assert found == {"lgrl_trainer.runs.train", "lgrl_trainer.tools", "lgrl_trainer.runs"}
