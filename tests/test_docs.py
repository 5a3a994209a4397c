"""The documentation: the site builds with warnings as errors, every snippet the README and the docs
show runs, every generated table matches the committed output it is rendered from, and the API and
configs references cover what they document.

How snippets are found and run (and how a block is marked not to run) is documented on the page
``docs/contributing.md``; the rules live here, in :func:`snippets` and :func:`run_shell`.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS_INSTALL = "pip install -e '.[docs]' (from a source checkout)"


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


docgen = _load("docgen", ROOT / "scripts" / "docgen.py")


def pages() -> list[Path]:
    """The Markdown the project shows: the README and every page under docs/."""
    return docgen.pages()


# -- snippets ------------------------------------------------------------------------------------
FENCE = re.compile(r"^(?P<indent>\s*)(?P<fence>`{3,}|~{3,})(?P<info>[^`]*)$")
DIRECTIVE = re.compile(r"^\s*<!-- docs-test: (?P<text>.*?) -->\s*$")
PYTHON = {"python", "py", "pycon"}
SHELL = {"bash", "sh", "shell", "console"}
YAML = {"yaml", "yml"}
#: Appended to the commands the pages show, so that they run in seconds (the docs say so).
SHORTEN = {
    "run": ["--set", "horizon=0.2", "--set", "output.figures=false", "--no-progress"],
    "reproduce": ["--set", "horizon=0.2", "--set", "output.figures=false", "--no-progress"],
    "sweep": ["--set", "set.horizon=0.2", "--no-progress"],
    "study": ["--set", "set.horizon=0.2", "--no-progress"],
}


@dataclass
class Snippet:
    """A fenced block of a page: where it is, its language, its text and how to run it."""

    page: Path
    line: int  # 1-based line of the opening fence
    lang: str
    text: str
    skip: str | None = None
    slow: str | None = None
    exit: int = 0
    replace: list[tuple[str, str]] = field(default_factory=list)

    @property
    def where(self) -> str:
        page = self.page.relative_to(ROOT) if self.page.is_relative_to(ROOT) else self.page
        return f"{page}:{self.line}"

    def code(self) -> str:
        text = self.text
        for old, new in self.replace:
            if old not in text:
                raise AssertionError(f"{self.where}: replace {old!r}: not in the block")
            text = text.replace(old, new)
        return text


def parse_directive(text: str, where: str) -> dict:
    """``skip (REASON)``, ``slow (REASON)``, ``exit N`` or ``replace "OLD" "NEW"``, as keyword
    arguments of :class:`Snippet`."""
    for word in ("skip", "slow"):
        if text.startswith(word):
            reason = re.fullmatch(rf"{word} \((?P<reason>.+)\)", text)
            if not reason or not reason.group("reason").strip():
                raise ValueError(
                    f"{where}: expected 'docs-test: {word} (REASON)' with a reason, got {text!r}"
                )
            return {word: reason.group("reason")}
    if text.startswith("exit"):
        m = re.fullmatch(r"exit (\d+)", text)
        if not m:
            raise ValueError(f"{where}: expected 'docs-test: exit N', got {text!r}")
        return {"exit": int(m.group(1))}
    if text.startswith("replace"):
        args = shlex.split(text)[1:]
        if len(args) != 2:
            raise ValueError(f'{where}: expected \'docs-test: replace "OLD" "NEW"\', got {text!r}')
        return {"replace": [tuple(args)]}
    raise ValueError(
        f"{where}: unknown directive {text!r} (skip (REASON), slow (REASON), exit N, replace OLD NEW)"
    )


def snippets(page: Path, text: str | None = None) -> list[Snippet]:
    """Every fenced block of ``page`` with the directives on the lines right before it."""
    lines = (page.read_text(encoding="utf-8") if text is None else text).splitlines()
    out, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, indent = m.group("fence"), len(m.group("indent"))
        lang = (m.group("info").strip().split() or [""])[0].lower()
        j = i + 1
        while j < len(lines) and not re.match(rf"^\s*{re.escape(fence)}{fence[0]}*\s*$", lines[j]):
            j += 1
        body = "\n".join(x[min(indent, len(x) - len(x.lstrip(" "))) :] for x in lines[i + 1 : j])
        kwargs: dict = {"replace": []}
        k = i - 1
        while k >= 0 and (d := DIRECTIVE.match(lines[k])):
            parsed = parse_directive(d.group("text"), f"{page.name}:{k + 1}")
            kwargs["replace"] = parsed.pop("replace", []) + kwargs["replace"]
            kwargs.update(parsed)
            k -= 1
        out.append(Snippet(page, i + 1, lang, body + "\n", **kwargs))
        i = j + 1
    return out


def all_snippets() -> list[Snippet]:
    return [s for p in pages() for s in snippets(p)]


@pytest.fixture
def scratch(tmp_path, monkeypatch):
    """A working folder in which the repository's configs, experiments, scripts and docs are
    visible (as the pages assume, run from a clone) and anything written stays in tmp_path."""
    for name in ("configs", "experiments", "scripts", "docs"):
        (tmp_path / name).symlink_to(ROOT / name)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PATH", f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))  # `python experiments/x.py` imports experiments.*
    return tmp_path


def shell_commands(sn: Snippet) -> list[str]:
    """The commands of a shell block: comments and blank lines left out, ``\\`` continuations joined;
    in a ``console`` block only the ``$ `` lines (the others are output)."""
    cmds, current = [], ""
    for raw in sn.code().splitlines():
        line = raw.rstrip()
        if sn.lang == "console" and not current:
            if not line.startswith("$ "):
                continue
            line = line[2:]
        if not current and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if line.endswith("\\"):
            current += line[:-1].strip() + " "
            continue
        current += line.strip()
        try:
            shlex.split(current, comments=True)
        except ValueError:  # a quote still open: the command goes on on the next line, as in bash
            current += " "
            continue
        cmds.append(current)
        current = ""
    if current:
        cmds.append(current)
    return cmds


def shortened(argv: list[str]) -> list[str]:
    """A ``mann-torch`` command with the arguments of ``SHORTEN`` appended (unless it sets the
    horizon itself, or resumes a sweep, which takes no ``--set``)."""
    if len(argv) < 2 or argv[0] != "mann-torch" or "--resume" in argv or any("horizon=" in a for a in argv):
        return argv
    return argv + SHORTEN.get(argv[1], [])


def run_shell(cmd: str) -> tuple[int, str]:
    """Run one command: a plain ``mann-torch`` line in this process (its ``main``), anything else
    (pipes, other programs) with bash. Returns the exit status and the output."""
    argv = shlex.split(cmd, comments=True)
    if argv and argv[0] == "mann-torch" and not re.search(r"[|;&<>$`*]", cmd):
        from mann_torch.runner.cli import main

        out = io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            try:
                code = main(shortened(argv)[1:])
            except SystemExit as exc:  # argparse's --help and usage errors
                code = exc.code if isinstance(exc.code, int) else 1
        return code, out.getvalue()
    proc = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, check=False, timeout=600)
    return proc.returncode, proc.stdout + proc.stderr


def check_yaml(sn: Snippet) -> None:
    """A YAML block parses with the configs' loader, and validates as what it is: a sweep or study
    file (it names a ``base``) against the sweep schema, else an experiment config."""
    from mann_torch.runner.config import parse_config, yaml_load
    from mann_torch.runner.study import StudySpec
    from mann_torch.runner.sweep import SweepConfig

    data = yaml_load(sn.code())
    if not isinstance(data, dict):
        return
    if "base" in data:
        study = data.pop("study", None)
        SweepConfig.model_validate(data)
        if study is not None:
            StudySpec.model_validate(study)
    else:
        parse_config(data)


def _by_page(kind: set[str]) -> list:
    groups: dict[Path, list[Snippet]] = {}
    for s in all_snippets():
        if s.lang in kind:
            groups.setdefault(s.page, []).append(s)
    return [
        pytest.param(
            v, id=str(k.relative_to(ROOT)), marks=[pytest.mark.slow] if any(s.slow for s in v) else []
        )
        for k, v in groups.items()
    ]


def _each(kind: set[str]) -> list:
    return [
        pytest.param(s, id=s.where, marks=[pytest.mark.slow] if s.slow else [])
        for s in all_snippets()
        if s.lang in kind
    ]


@pytest.mark.parametrize("page_snippets", _by_page(PYTHON))
def test_python_snippets_of_a_page_run_in_order(page_snippets, scratch):
    namespace: dict = {"__name__": "__docs__"}
    ran = 0
    for sn in page_snippets:
        if sn.skip:
            continue
        exec(compile(sn.code(), sn.where, "exec"), namespace)
        ran += 1
    if not ran:
        pytest.skip("every Python block of this page is marked not to run")


@pytest.mark.parametrize("sn", _each(SHELL))
def test_shell_snippet_runs(sn, scratch):
    if sn.skip:
        pytest.skip(f"marked not to run: {sn.skip}")
    cmds = shell_commands(sn)
    assert cmds, f"{sn.where}: a shell block without a command"
    for cmd in cmds:
        code, out = run_shell(cmd)
        assert code == sn.exit, f"{sn.where}: `{cmd}` exited {code}, expected {sn.exit}:\n{out[-3000:]}"


@pytest.mark.parametrize("sn", _each(YAML))
def test_yaml_snippet_is_a_valid_config(sn):
    if sn.skip:
        pytest.skip(f"marked not to run: {sn.skip}")
    check_yaml(sn)


# -- the extractor's own rules ---------------------------------------------------------------------
PAGE = """# A page

<!-- docs-test: skip (starts a server) -->
```bash
tensorboard --logdir runs
```

<!-- docs-test: exit 2 -->
<!-- docs-test: replace "horizon=30.0" "horizon=0.1" -->
```bash
mann-torch run configs/scenario1.yaml --set horizon=30.0 \\
  --set constants.K=-1   # refused
```

```console
$ echo hello
hello
```

- In a list:

  ```python
  x = 1
  ```

```text
mann-torch run CONFIG
```
"""


def test_the_extractor_reads_blocks_directives_and_continuations(tmp_path):
    page = tmp_path / "page.md"
    found = snippets(page, PAGE)
    assert [(s.lang, s.line) for s in found] == [
        ("bash", 4),
        ("bash", 10),
        ("console", 15),
        ("python", 22),
        ("text", 26),
    ]
    assert found[0].skip == "starts a server"
    assert (found[1].exit, found[1].replace) == (2, [("horizon=30.0", "horizon=0.1")])
    assert shell_commands(found[1]) == [
        "mann-torch run configs/scenario1.yaml --set horizon=0.1 --set constants.K=-1   # refused"
    ]
    assert shell_commands(found[2]) == ["echo hello"]
    assert found[3].text == "x = 1\n"


def test_a_quoted_argument_may_span_lines(tmp_path):
    page = "<!-- docs-test: slow (a long study) -->\n```bash\nmann-torch sweep s.yaml --set 'grid={a: [1],\n"
    page += "  b: [2]}'\necho done\n```\n"
    sn = snippets(tmp_path / "p.md", page)[0]
    assert sn.slow == "a long study"
    assert shell_commands(sn) == ["mann-torch sweep s.yaml --set 'grid={a: [1], b: [2]}'", "echo done"]


@pytest.mark.parametrize(
    "directive",
    ["skip", "skip ()", "slow", "exit two", 'replace "a"', "run slowly"],
    ids=lambda d: d or "empty",
)
def test_a_malformed_directive_is_refused(directive, tmp_path):
    with pytest.raises(ValueError, match=r"docs-test|directive"):
        snippets(tmp_path / "p.md", f"<!-- docs-test: {directive} -->\n```bash\necho\n```\n")


def test_a_failing_snippet_fails_and_a_replace_must_match(tmp_path, scratch):
    bad = snippets(tmp_path / "p.md", "```bash\nmann-torch run configs/no_such.yaml\n```\n")[0]
    code, out = run_shell(shell_commands(bad)[0])
    assert code == 2 and "no_such" in out
    sn = snippets(tmp_path / "p.md", '<!-- docs-test: replace "30.0" "1.0" -->\n```python\nx = 2\n```\n')[0]
    with pytest.raises(AssertionError, match="not in the block"):
        sn.code()


def test_mann_torch_lines_are_shortened_unless_they_set_the_horizon():
    assert shortened(["mann-torch", "run", "c.yaml"]) == ["mann-torch", "run", "c.yaml", *SHORTEN["run"]]
    assert shortened(["mann-torch", "run", "c.yaml", "--set", "horizon=1"]) == [
        "mann-torch",
        "run",
        "c.yaml",
        "--set",
        "horizon=1",
    ]
    assert shortened(["mann-torch", "sweep", "--resume", "d"]) == ["mann-torch", "sweep", "--resume", "d"]


# -- generated blocks ----------------------------------------------------------------------------
def _blocks() -> list:
    return [pytest.param(b, id=b.where) for p in pages() for b in docgen.blocks_in(p)]


@pytest.mark.parametrize("block", _blocks())
def test_generated_block_matches_its_command(block):
    assert docgen.render(block.command) == block.content, (
        f"{block.where} differs from what `{block.command}` prints; run: python scripts/docgen.py update"
    )


def test_a_stale_block_is_found_and_rewritten(tmp_path):
    page = tmp_path / "page.md"
    cmd = "python scripts/docgen.py include docs/results/reproduction/scenario1/table.md"
    page.write_text(f"intro\n<!-- generated by: {cmd} -->\nold numbers\n{docgen.END}\nafter\n")
    assert [b.content for b, _ in docgen.stale([page])] == ["old numbers\n"]
    docgen.update([page])
    text = page.read_text()
    assert "old numbers" not in text and text.endswith(f"{docgen.END}\nafter\n")
    assert docgen.stale([page]) == []


def test_include_prints_the_tables_asked_for():
    text = "# run\nnotes\n| a |\n|---|\n| 1 |\n\nmore\n| b |\n|---|\n| 2 |\n"
    assert docgen.table_of(text, 1) == "| a |\n|---|\n| 1 |\n"
    assert docgen.table_of(text, 2) == "| b |\n|---|\n| 2 |\n"
    with pytest.raises(SystemExit, match="--table 3: expected 1 to 2"):
        docgen.table_of(text, 3)


def test_the_reproduction_page_is_rendered_from_the_committed_output():
    page = (ROOT / "docs" / "reproduction.md").read_text()
    assert "<!-- generated by: python scripts/docgen.py reproduction docs/results/reproduction -->" in page
    for scenario in ("scenario1", "scenario2", "scenario3"):
        assert (ROOT / "docs/results/reproduction" / scenario / "metrics.json").is_file()


# -- references ----------------------------------------------------------------------------------
def _api_targets() -> tuple[set[str], set[str]]:
    """``(objects, whole modules)`` that the API pages document (``::: path``; a module whose
    directive restricts ``members`` counts only for the members it names)."""
    objects, modules = set(), set()
    for page in (ROOT / "docs" / "api").glob("*.md"):
        text = page.read_text()
        for m in re.finditer(r"^::: (\S+)\n((?:    .*\n|\n)*)", text, re.M):
            path, opts = m.group(1), m.group(2)
            members = re.search(r"members: \[([^\]]*)\]", opts)
            if members:
                objects |= {f"{path}.{x.strip()}" for x in members.group(1).split(",")}
            else:
                objects.add(path)
                modules.add(path)
    return objects, modules


def _public(module_name: str) -> list[str]:
    return list(importlib.import_module(module_name).__all__)


def _submodules(package: str) -> list[str]:
    import pkgutil

    path = importlib.import_module(package).__path__
    return [f"{package}.{m.name}" for m in pkgutil.iter_modules(path) if not m.name.startswith("_")]


#: The public API: the package's names, the model's modules, and every module of the packages
#: whose modules are all public (a module added there is undocumented until a page lists it). Of
#: the runner, its entry points (below), the sweep's store and its batching.
PUBLIC_MODULES = [
    "mann_torch",
    *(
        f"mann_torch.{m}"
        for m in ("network", "memory", "layer", "controller", "layout", "plants", "references")
        + ("changes", "noise", "closed_loop", "online", "tuning", "errors")
    ),
    "mann_torch.envs",
    *_submodules("mann_torch.envs"),
    *_submodules("mann_torch.outputs"),
    *_submodules("mann_torch.solve"),
    "mann_torch.runner.store",
    "mann_torch.runner.batching",
    "mann_torch.oracle.scipy_loop",
]

_MISSING = object()


def _object_at(path: str):
    """The object at a dotted path (its longest importable module, then attributes)."""
    parts = path.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ImportError:
            continue
        for attr in parts[k:]:
            obj = getattr(obj, attr, _MISSING)
        return obj
    return _MISSING


def _documented(module_name: str, name: str, objects: set[str], modules: set[str]) -> bool:
    """Whether a page renders ``module_name.name``: its module whole, that path, the object's own
    definition, or another path that holds the same object (``mann_torch.X`` for ``mann_torch.x.X``)."""
    if module_name in modules or f"{module_name}.{name}" in objects:
        return True
    obj = getattr(importlib.import_module(module_name), name)
    home = getattr(obj, "__module__", None)
    if isinstance(home, str) and (home in modules or f"{home}.{getattr(obj, '__qualname__', '')}" in objects):
        return True
    exported = {f"{m}.{name}" for m in modules if name in getattr(_object_at(m), "__all__", ())}
    return any(_object_at(path) is obj for path in objects | exported)


@pytest.mark.parametrize("module_name", PUBLIC_MODULES)
def test_the_api_reference_documents_every_public_name(module_name):
    if module_name.startswith("mann_torch.envs."):
        pytest.importorskip("gymnasium", reason="the environments need the gym extra")
    objects, modules = _api_targets()
    missing = [n for n in _public(module_name) if not _documented(module_name, n, objects, modules)]
    assert not missing, f"docs/api/ does not document {module_name}: {missing} (add `::: {module_name}.NAME`)"


def test_the_api_reference_documents_the_runner_entry_points():
    objects, _ = _api_targets()
    for path in (
        "mann_torch.runner.cli.main",
        "mann_torch.runner.config.load_config",
        "mann_torch.runner.experiment.run_experiment",
        "mann_torch.runner.reproduce.reproduce",
        "mann_torch.runner.sweep.run_sweep",
        "mann_torch.runner.study.run_study",
    ):
        assert path in objects, f"docs/api/runner.md does not document {path}"


def test_the_configs_reference_covers_every_field():
    page = (ROOT / "docs" / "configs.md").read_text()
    roots = re.findall(
        r"<!-- generated by: python scripts/docgen.py configs (\S+)(?: --prefix (\S+))? -->", page
    )
    assert ("mann_torch.runner.config:ExperimentConfig", "") in roots
    for model, prefix in roots:
        keys = docgen.config_keys(docgen.import_model(model), prefix)
        assert keys, model
        missing = [k for k in keys if f"| `{k}` |" not in page]
        assert not missing, f"docs/configs.md lacks {missing}: python scripts/docgen.py update"


def test_the_configs_renderer_reads_descriptions_from_the_schema():
    from typing import Annotated

    from pydantic import Field

    from mann_torch.runner.config import StrictModel

    class Inner(StrictModel):
        depth: Annotated[int, Field(ge=1, le=9)] = 3
        """How deep."""

    class Outer(StrictModel):
        """An outer section."""

        #: The rate, per second.
        rate: Annotated[float, Field(gt=0)] = 1e-8
        label: str = Field("x", description="A label.")
        inner: dict[str, Inner] = Field(default_factory=dict)

    sys.modules[__name__].Outer = Outer  # importable as tests.test_docs:Outer
    assert docgen.config_keys(Outer) == ["rate", "label", "inner", "inner.<name>.depth"]
    args = docgen._parser().parse_args(["configs", f"{__name__}:Outer"])
    text = docgen.cmd_configs(args)
    assert "| `rate` | float | `1e-8` | > 0 | The rate, per second. |" in text
    assert '| `label` | str | `"x"` |  | A label. |' in text
    assert "| `inner.<name>.depth` | int | `3` | >= 1, <= 9 | How deep. |" in text


def _project_files() -> list[Path]:
    files = [ROOT / "README.md", ROOT / "pyproject.toml", ROOT / "constraints-cpu.txt", ROOT / "mkdocs.yml"]
    for folder in ("docs", "mann_torch", "tests", "experiments", "configs", "scripts", ".ci"):
        files += [p for p in (ROOT / folder).rglob("*") if p.is_file() and p.suffix not in (".png", ".npz")]
    return [p for p in files if p.is_file() and "__pycache__" not in p.parts]


def test_nothing_cites_the_private_design_notes():
    needles = ("DESIGN" + ".md", "STYLE" + ".md")  # spelled apart so that this file does not match
    cited = [
        f"{p.relative_to(ROOT)}: {n}"
        for p in _project_files()
        for n in needles
        if n in p.read_text(encoding="utf-8", errors="replace")
    ]
    assert not cited, f"the design notes are not part of the project; link docs/paper.md instead: {cited}"


ISSUE_OR_HASH = re.compile(
    r"\b[Ii]ssues? #?\d+"  # "issue 5", "issues 4 and 5"
    r"|(?<![\w/.-])#\d+\b"  # "#27"
    r"|\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*\d)[0-9a-f]{7,40}\b"  # a hash: hex digits with a letter and a digit
)


def test_user_facing_pages_cite_no_issue_numbers_or_commit_hashes():
    found = []
    for page in pages():
        rel = str(page.relative_to(ROOT))
        if rel.startswith(("docs/bench/", "docs/results/")):
            continue
        text = re.sub(r"!?\[[^\]]*\]\([^)]*\)", "", page.read_text())  # file names in links may hold anything
        found += [f"{rel}: {m.group(0)}" for m in ISSUE_OR_HASH.finditer(text)]
    assert not found, found


def test_docstrings_messages_and_configs_cite_no_issue_numbers_or_commit_hashes():
    """What a user reads beyond the pages: the package's docstrings and messages, the scripts and
    experiments they run, the configs they copy."""
    found = []
    for folder in ("mann_torch", "scripts", "experiments", "configs"):
        for path in sorted((ROOT / folder).rglob("*")):
            if path.is_file() and path.suffix in (".py", ".sh", ".yaml", ".yml", ".md", ""):
                rel = path.relative_to(ROOT)
                found += [f"{rel}: {m.group(0)}" for m in ISSUE_OR_HASH.finditer(path.read_text())]
    assert not found, found


# -- the site ------------------------------------------------------------------------------------
def _strict_build(project: Path, site: Path) -> subprocess.CompletedProcess:
    """``mkdocs build --strict`` of ``project`` into ``site``. Not ``--quiet``: that hides the
    warnings from the strict count, and a broken link would pass."""
    return subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=project,
        capture_output=True,
        text=True,
        check=False,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
        timeout=600,
    )


def test_the_docs_build_with_warnings_as_errors(tmp_path):
    for module in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python"):
        if importlib.util.find_spec(module.split(".")[0]) is None or importlib.util.find_spec(module) is None:
            pytest.skip(f"building the docs needs {module.split('.')[0]}: {DOCS_INSTALL}")
    site = tmp_path / "site"
    proc = _strict_build(ROOT, site)
    warnings = "\n".join(line for line in proc.stderr.splitlines() if not line.startswith("INFO"))
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{warnings[-6000:]}"
    model = (site / "api" / "model" / "index.html").read_text()
    assert 'id="mann_torch.BacksteppingMANN"' in model
    assert "<code>(*b, m+1, N)</code>" in model  # a shape from a compact parameter list, rendered
    paper = (site / "paper" / "index.html").read_text()
    assert 'href="../api/model/#mann_torch.memory.memory_write"' in paper  # a checked cross-reference


def test_the_strict_build_fails_on_a_broken_link(tmp_path):
    """The build the test above runs, on a two-line site with this project's link validation and
    a link to a page that does not exist: it must fail, naming the link."""
    if importlib.util.find_spec("mkdocs") is None:
        pytest.skip(f"building the docs needs mkdocs: {DOCS_INSTALL}")
    import yaml

    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "index.md").write_text("# Home\n\nSee [the missing page](missing.md).\n")
    cfg = {"site_name": "probe", "strict": True, "docs_dir": "docs", "nav": [{"Home": "index.md"}]}
    cfg["validation"] = {"links": {"not_found": "warn", "anchors": "warn"}}
    (tmp_path / "mkdocs.yml").write_text(yaml.safe_dump(cfg))
    proc = _strict_build(tmp_path, tmp_path / "site")
    assert proc.returncode != 0 and "missing.md" in proc.stderr


def test_the_strict_build_is_configured_to_fail_on_broken_links():
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_multi_constructor("tag:yaml.org,2002:python/", lambda loader, suffix, node: None)
    cfg = yaml.load((ROOT / "mkdocs.yml").read_text(), Loader=Loader)
    assert cfg["strict"] is True
    assert cfg["validation"]["links"]["not_found"] == "warn"
    assert cfg["validation"]["links"]["anchors"] == "warn"


# -- the docstring reader (scripts/griffe_rst.py) -------------------------------------------------
@pytest.fixture(scope="module")
def griffe_rst():
    pytest.importorskip("griffe", reason=f"the docstring reader needs griffe: {DOCS_INSTALL}")
    return _load("griffe_rst", ROOT / "scripts" / "griffe_rst.py")


def test_compact_parameters_become_one_item_each_and_prose_leaves_the_section(griffe_rst):
    body = "x: ``(*b, m)``;  W_hat, V_hat: the weights,\ncontinued;  k: 3\n\nReturns ``None`` if empty.\n"
    items, trailer = griffe_rst._split_items(body, ["x", "W_hat", "V_hat", "k"])
    assert items == (
        "x\n    ``(*b, m)``\nW_hat\n    the weights, continued\nV_hat\n    the weights, continued\nk\n    3\n"
    )
    assert trailer == "Returns ``None`` if empty.\n\n"
    assert griffe_rst._split_items("Prose first: x is\nneeded.\n", ["x"]) == (
        "Prose first: x is\nneeded.\n",
        "",
    )


def test_math_and_code_blocks_become_markdown(griffe_rst):
    text = "Intro.\n\n.. math:: a = b\n    + c\n\n.. code-block:: yaml\n\n    k: 1\n\nEnd :math:`x^2`."
    assert (
        griffe_rst.rewrite_blocks(text) == "Intro.\n\n$$\na = b\n+ c\n$$\n\n```yaml\nk: 1\n```\n\nEnd $x^2$."
    )


def test_roles_become_checked_references(griffe_rst, caplog):
    import griffe

    pkg = griffe.load("mann_torch")
    obj = pkg["closed_loop"]
    good = griffe_rst.rewrite_roles(":class:`~mann_torch.ClosedLoop` and :func:`torch.sigmoid`", obj, pkg)
    assert good == (
        '<autoref identifier="mann_torch.closed_loop.ClosedLoop" optional><code>ClosedLoop</code></autoref>'
        " and `torch.sigmoid`"
    )
    with caplog.at_level("WARNING"):
        griffe_rst.rewrite_roles(":func:`mann_torch.no_such_function`", obj, pkg)
    assert "names nothing in mann_torch" in caplog.text


def test_lazily_exported_names_resolve_to_their_definition(griffe_rst):
    """``mann_torch.envs`` loads its environments on first use (gymnasium is optional): a reference
    through the package is the class where it is defined, and a name it does not export is none."""
    import griffe

    pkg = griffe.load("mann_torch")
    vector = pkg["envs.vector"]
    assert griffe_rst.resolve("mann_torch.envs.StrictFeedbackEnv", vector, pkg) == (
        "mann_torch.envs.strict_feedback.StrictFeedbackEnv"
    )
    assert griffe_rst.resolve("mann_torch.envs.SampledPlants", vector, pkg) is None  # not in __all__
    assert griffe_rst.resolve("mann_torch.envs.NoSuchEnv", vector, pkg) is None


def test_comments_above_an_attribute_become_its_docstring(griffe_rst):
    import griffe

    pkg = griffe.load("mann_torch")
    doc = griffe_rst.comment_docstring(pkg["envs.ENV_ID"])
    assert doc.value.startswith("The id under which the environment is registered with gymnasium:")
    assert griffe_rst.comment_docstring(pkg["envs.register"]) is None  # no comment above it


def test_the_readme_links_to_pages_that_exist():
    """The README is not part of the site (whose build checks its own links): check its relative
    links here, so that moving a page cannot leave a dead link on the front page."""
    text = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\((?!https?://|#)([^)#\s]+)", text)
    assert links, "the README links to no page"
    missing = [link for link in links if not (ROOT / link).exists()]
    assert not missing, f"README.md links to missing files: {missing}"
