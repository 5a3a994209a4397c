"""The package's rooms along the data path import only from the rooms before them (README, Layout)."""

import ast
from pathlib import Path

import mann_torch

PKG = Path(mann_torch.__file__).parent
# each room and the rooms it may import from (the model is everything flat at the top)
ALLOWED = {
    "model": {"model"},
    "solve": {"model", "solve"},
    "outputs": {"model", "solve", "outputs"},
    "runner": {"model", "solve", "outputs", "runner", "oracle"},
    "oracle": {"oracle"},  # independent of the package it checks
    # the controller in someone else's loop and the gymnasium environments: users of the solve layer
    "online": {"model", "solve", "online"},
    "envs": {"model", "solve", "online", "envs"},
}


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) >= 2 and parts[1] in ALLOWED else "model"


def _imports(path: Path, module: str):
    """The mann_torch modules that ``path`` (module ``module``) imports, absolute names."""
    tree = ast.parse(path.read_text())
    package = module.rsplit(".", 1)[0] if path.name != "__init__.py" else module
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
                names = [target] if node.module else [f"{target}.{a.name}" for a in node.names]
            else:
                names = [node.module or ""]
            yield from (n for n in names if n.startswith("mann_torch"))
        elif isinstance(node, ast.Import):
            yield from (a.name for a in node.names if a.name.startswith("mann_torch"))


def test_no_room_reaches_back_up_the_data_path():
    bad = []
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG.parent).with_suffix("")
        module = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        room = "model" if module == "mann_torch" else _room(module)
        if module == "mann_torch":  # the public API re-exports from every room
            continue
        bad += [
            f"{module} ({room}) imports {target} ({_room(target)})"
            for target in _imports(path, module)
            if target != "mann_torch" and _room(target) not in ALLOWED[room]
        ]
    assert not bad, "\n".join(bad)


def test_the_check_sees_a_violation():
    """The rule above catches an import back up the path (so it can fail)."""
    assert _room("mann_torch.runner.config") == "runner" and _room("mann_torch.controller") == "model"
    assert "runner" not in ALLOWED["solve"] and "outputs" not in ALLOWED["solve"]
    assert _room("mann_torch.online") == "online" and "online" not in ALLOWED["solve"]
    seen = set(
        _imports(PKG / "solve" / "simulate.py", "mann_torch.solve.simulate")
    )  # relative imports resolved
    assert "mann_torch.closed_loop" in seen and "mann_torch.solve.dopri5" in seen
