"""A griffe extension that reads mann_torch's docstrings as mkdocstrings renders them.

The docstrings are numpydoc with Sphinx markup; mkdocstrings renders Markdown. Before griffe
parses a docstring this extension rewrites, in its text:

* cross-reference roles (``:class:`~mann_torch.ClosedLoop```, ``:func:`simulate```,
  ``:meth:`forward```, ``:mod:`.rundir```) as links to the API reference: the target is resolved
  in the loaded package (relative to the object, its class, its module, then ``mann_torch``; a
  name that a module exports in ``__all__`` but loads on first use, as ``mann_torch.envs`` does,
  is the one object of that name inside that module); a ``mann_torch`` target that does not exist
  is a warning, which fails the strict build (a renamed object cannot leave a dead reference
  behind); a target outside the package (``torch``, builtins) stays plain code;
* ``#:`` comments above an attribute as its docstring, where it has none;
* ``.. math::`` blocks and ``:math:`` roles as MathJax (``$$ ... $$``, ``$ ... $``);
* ``.. code-block:: LANG`` blocks as fenced code;
* the compact parameter lists of this project (``x_tilde: ``(*b, m)``;  W_hat: ``(*b, N+1)``;``,
  several parameters on a line, continuation lines unindented, ``N, n_s:`` for two names) as one
  numpydoc item per parameter, split only at names of the signature, so that each parameter gets
  its own description and its own default.
"""

from __future__ import annotations

import builtins
import re

import griffe

LOG = griffe.logger
ROLE = re.compile(r":(?P<role>class|func|meth|mod|attr|data|obj|exc):`(?P<target>[^`]+)`")
MATH_ROLE = re.compile(r":math:`(?P<tex>[^`]+)`")
SECTION = re.compile(r"^(?P<title>[A-Z][A-Za-z ]+)\n-{3,}$", re.M)
PARAM_SECTIONS = ("Parameters", "Other Parameters")


# -- cross-references ----------------------------------------------------------------------------
def _member(obj, dotted: str):
    """The member of ``obj`` at the dotted path ``dotted``, or ``None``."""
    try:
        for part in dotted.split("."):
            obj = obj.members[part]
    except (KeyError, AttributeError, griffe.AliasResolutionError):
        return None
    return obj


def _path_of(found) -> str:
    if isinstance(found, griffe.Alias):
        return found.target_path
    return found.path


def resolve(target: str, obj, package) -> str | None:
    """The path of ``target`` as seen from ``obj``, or ``None`` when the package does not hold it."""
    if target.startswith("."):  # relative to the module's package: ".rundir", "..errors"
        module = obj if obj.is_module else obj.module
        base = module if module.is_package or module.is_subpackage else module.parent
        level = len(target) - len(target.lstrip("."))
        for _ in range(level - 1):
            base = base.parent
        found = _member(base, target.lstrip("."))
        return None if found is None else _path_of(found)
    if target.split(".")[0] == package.name:
        found = _member(package, target.split(".", 1)[1]) if "." in target else package
        if found is None and "." in target:
            return _lazy_export(target, package)
        return _path_of(found)
    scopes = []
    scope = obj
    while scope is not None:
        scopes.append(scope)
        scope = scope.parent
    scopes.append(package)
    for scope in scopes:
        found = _member(scope, target)
        if found is not None:
            return _path_of(found)
    # a name defined once in the object's module, or else once in the package
    found = _by_name(package).get(target, [])
    module = (obj if obj.is_module else obj.module).path
    local = [p for p in found if p.startswith(module + ".")]
    for candidates in (local, found):
        if len(candidates) == 1:
            return candidates[0]
    return None


def _lazy_export(target: str, package) -> str | None:
    """The object behind ``module.Name`` when ``module`` lists ``Name`` in ``__all__`` but loads it
    on first use (a module ``__getattr__``, as ``mann_torch.envs`` does for gymnasium): the one
    object of that name defined inside ``module``'s package, or ``None``."""
    parent, name = target.rsplit(".", 1)
    module = _member(package, parent.split(".", 1)[1]) if "." in parent else package
    if module is None or not module.is_module or name not in (module.exports or ()):
        return None
    inside = [p for p in _by_name(package).get(name, []) if p.startswith(module.path + ".")]
    return inside[0] if len(inside) == 1 else None


_INDEX: dict[str, dict[str, list[str]]] = {}


def _by_name(package) -> dict[str, list[str]]:
    """``{name or Class.member: [paths]}`` of every object the package defines (aliases left out)."""
    if package.path not in _INDEX:
        index: dict[str, list[str]] = {}

        def walk(obj, owner: str = "") -> None:
            for name, member in obj.members.items():
                if member.is_alias:
                    continue
                index.setdefault(name, []).append(member.path)
                if owner:
                    index.setdefault(f"{owner}.{name}", []).append(member.path)
                walk(member, name if member.is_class else "")

        walk(package)
        _INDEX[package.path] = index
    return _INDEX[package.path]


def _outside(target: str, package_name: str) -> bool:
    """Whether ``target`` names something outside the package (builtins, torch, numpy, ...)."""
    head = target.lstrip("~").split(".")[0]
    return hasattr(builtins, head) or (head != package_name and "." in target and not target.startswith("."))


def rewrite_roles(text: str, obj, package) -> str:
    def link(m: re.Match) -> str:
        raw = m.group("target")
        short = raw.startswith("~")
        target = raw.lstrip("~")
        title = target.rsplit(".", 1)[-1] if short else target.lstrip(".")
        path = resolve(target, obj, package)
        if path is None:
            # an unqualified attribute may be a buffer or an instance attribute, which static
            # analysis cannot see; anything else of the package's must exist
            if not _outside(target, package.name) and not (m.group("role") == "attr" and "." not in target):
                LOG.warning(f"{obj.path}: the reference {m.group(0)} names nothing in {package.name}")
            return f"`{title}`"
        return f'<autoref identifier="{path}" optional><code>{title}</code></autoref>'

    return ROLE.sub(link, text)


# -- math and code blocks ------------------------------------------------------------------------
def _indented_block(lines: list[str], start: int) -> tuple[list[str], int]:
    """The indented lines from ``start`` on (blank lines inside kept), dedented, and the end."""
    end = start
    while end < len(lines) and (not lines[end].strip() or lines[end].startswith((" ", "\t"))):
        end += 1
    while end > start and not lines[end - 1].strip():
        end -= 1
    block = lines[start:end]
    while block and not block[0].strip():
        block = block[1:]
    indent = min((len(x) - len(x.lstrip()) for x in block if x.strip()), default=0)
    return [x[indent:] for x in block], end


def rewrite_blocks(text: str) -> str:
    lines, out, i = text.split("\n"), [], 0
    while i < len(lines):
        line = lines[i]
        stripped = line.strip()
        pad = line[: len(line) - len(line.lstrip())]
        if stripped.startswith(".. math::"):
            first = stripped[len(".. math::") :].strip()
            block, end = _indented_block(lines, i + 1)
            tex = ([first] if first else []) + block
            groups = "\n".join(tex).strip("\n").split("\n\n")  # blank lines separate equations
            for k, g in enumerate(groups):
                out += [f"{pad}$$", *(pad + x for x in g.split("\n") if x.strip()), f"{pad}$$"]
                if k + 1 < len(groups) or (end < len(lines) and lines[end].strip()):
                    out.append("")
            i = end
            continue
        m = re.match(r"\.\. code-block::\s*(\S*)", stripped)
        if m:
            block, end = _indented_block(lines, i + 1)
            out += [f"{pad}```{m.group(1)}", *(pad + x for x in block), f"{pad}```"]
            i = end
            continue
        out.append(line)
        i += 1
    return MATH_ROLE.sub(lambda m: f"${m.group('tex')}$", "\n".join(out))


# -- compact parameter lists ---------------------------------------------------------------------
def _parameter_names(obj) -> list[str]:
    try:
        params = obj.parameters
    except (AttributeError, griffe.AliasResolutionError):
        return []
    return [p.name for p in params if p.name not in ("self", "cls")]


def rewrite_parameters(text: str, obj) -> str:
    names = _parameter_names(obj)
    if not names:
        return text
    heads = list(SECTION.finditer(text))
    pieces, last = [], 0
    for k, head in enumerate(heads):
        if head.group("title") not in PARAM_SECTIONS:
            continue
        body_start = head.end() + 1
        body_end = heads[k + 1].start() if k + 1 < len(heads) else len(text)
        items, trailer = _split_items(text[body_start:body_end], names)
        # prose after the items (a blank line, then unindented text) is no parameter: it goes
        # before the section, where numpydoc keeps free text
        pieces += [text[last : head.start()], trailer, text[head.start() : body_start], items]
        last = body_end
    return "".join(pieces) + text[last:]


def _split_items(body: str, names: list[str]) -> tuple[str, str]:
    """One numpydoc item per parameter from a section written ``a: ...;  b, c: ...``, and the
    paragraphs after the last item (``""`` if none)."""
    name = "|".join(re.escape(n) for n in sorted(names, key=len, reverse=True))
    item = re.compile(rf"(?:^|(?<=;)\s+|(?<=\n))(?P<names>(?:{name})(?:, (?:{name}))*)\s?:(?=\s|$)", re.M)
    starts = list(item.finditer(body))
    if not starts or starts[0].start() > len(body) - len(body.lstrip()):
        return body, ""  # prose before the first parameter: not this style
    trailer = ""
    out = []
    for j, m in enumerate(starts):
        stop = starts[j + 1].start() if j + 1 < len(starts) else len(body)
        desc = body[m.end() : stop]
        if j + 1 == len(starts):
            desc, trailer = _split_trailer(desc)
        desc = " ".join(desc.split()).rstrip(";").strip()
        out += [f"{n}\n    {desc}" if desc else n for n in m.group("names").split(", ")]
    return "\n".join(out) + "\n", trailer


def _split_trailer(desc: str) -> tuple[str, str]:
    """A last description and the unindented paragraphs after a blank line (kept as they were)."""
    parts = re.split(r"\n\s*\n(?=\S)", desc, maxsplit=1)
    return (parts[0], parts[1].rstrip("\n") + "\n\n") if len(parts) == 2 else (desc, "")


# -- the extension -------------------------------------------------------------------------------
def comment_docstring(attr) -> griffe.Docstring | None:
    """The ``#:`` comment lines right above an attribute's assignment (Sphinx's form, which
    griffe does not read and ``scripts/docgen.py`` does) as its docstring, or ``None``."""
    lines = attr.module.lines if attr.lineno else []
    k = (attr.lineno or 1) - 2  # the line above the assignment, 0-based
    found: list[str] = []
    while 0 <= k < len(lines) and lines[k].strip().startswith("#:"):
        found.insert(0, lines[k].strip()[2:].strip())
        k -= 1
    if not found:
        return None
    return griffe.Docstring("\n".join(found), lineno=k + 2, parent=attr)


class RstDocstrings(griffe.Extension):
    """Rewrite every docstring of the loaded package (see the module docstring)."""

    def on_package(self, *, pkg, **kwargs) -> None:
        def walk(obj) -> None:
            if obj.is_alias:
                return
            if obj.docstring is None and obj.is_attribute:
                obj.docstring = comment_docstring(obj)
            if obj.docstring is not None:
                text = rewrite_blocks(obj.docstring.value)
                text = rewrite_parameters(text, obj)
                obj.docstring.value = rewrite_roles(text, obj, pkg)
            for member in obj.members.values():
                if not member.is_alias:
                    walk(member)

        walk(pkg)
