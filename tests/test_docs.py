"""The docs stay true to the tree: every design citation resolves to a section of
docs/design.md, its module map lists every module (and nothing that is gone), and the README's
and docs' relative links point at files that exist."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "docs" / "design.md"
SOURCES = [p for d in ("src/srf", "tests", "docs", "examples") for p in (ROOT / d).rglob("*")
           if p.suffix in (".py", ".md", ".toml") and p.is_file()] + [ROOT / "README.md", ROOT / "Makefile"]


def _sections() -> dict[int, str]:
    return {int(n): t for n, t in re.findall(r"^## (\d+)\. (.+)$", DESIGN.read_text(), re.M)}


def _module_map() -> str:
    text = DESIGN.read_text()
    return text[text.index("## 2. "):text.index("## 3. ")]


def test_design_citations_resolve():
    sections = _sections()
    assert sorted(sections) == list(range(1, len(sections) + 1))
    cited = {}
    for path in SOURCES:
        text = path.read_text(errors="replace")
        # "design §9", "design §9, §14", and within design.md itself "§9"
        pat = r"§(\d+)" if path == DESIGN else r"design(?:\.md)?\)? ?§(\d+)((?:, ?§\d+)*)"
        for m in re.finditer(pat, text):
            for n in re.findall(r"\d+", m.group(0)):
                cited.setdefault(int(n), []).append(str(path.relative_to(ROOT)))
        # the old notes' form must not survive: it pointed outside the repository
        assert not re.search(r"DESIGN(?: section)? \d", text), path
    assert cited, "no citations found: the pattern is wrong"
    missing = {n: where[:3] for n, where in cited.items() if n not in sections}
    assert not missing, missing


def test_module_map_lists_every_module():
    table = _module_map()
    listed = set(re.findall(r"^\| `([\w/]+\.py)` \|", table, re.M))
    src = ROOT / "src" / "srf"
    modules = {str(p.relative_to(src)) for p in src.rglob("*.py")
               if p.name != "__init__.py" and p.parent.name != "_kernels"}
    assert modules - listed == set(), "modules missing from design.md section 2"
    assert listed - modules == set(), "design.md section 2 lists modules that do not exist"
    kernels = {p.stem for p in (src / "_kernels").glob("*.py") if p.name != "__init__.py"}
    row = re.search(r"^\| `_kernels/` \|(.+)$", table, re.M).group(1)
    assert kernels == set(re.findall(r"`(\w+)`", row))


def test_relative_links_resolve():
    bad = []
    for path in [ROOT / "README.md", *(ROOT / "docs").glob("*.md")]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text()):
            if re.match(r"[a-z]+:", target):
                continue
            if not (path.parent / target).exists():
                bad.append(f"{path.relative_to(ROOT)}: {target}")
    assert not bad, bad


def _readme_commands() -> list[list[str]]:
    """The ``srf ...`` command lines of the README's code blocks (continuations joined,
    comments and ``&& ...`` tails dropped), split as a shell would."""
    import shlex

    text = (ROOT / "README.md").read_text()
    cmds = []
    for block in re.findall(r"```(?:sh)?\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            for part in line.split("&&"):
                if part.strip().startswith("srf "):
                    cmds.append(shlex.split(part, comments=True)[1:])
    return cmds


def test_readme_commands_parse():
    """Every srf command the README shows names a real command with real options (parsed by
    the CLI itself, not run)."""
    import typer

    from srf.cli import app

    group = typer.main.get_command(app)
    cmds = _readme_commands()
    assert len(cmds) > 15
    for words in cmds:
        cmd = group.commands.get(words[0])
        assert cmd is not None, words
        ctx = cmd.make_context(words[0], list(words[1:]), resilient_parsing=False)
        ctx.close()
