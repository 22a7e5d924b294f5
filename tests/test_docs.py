"""The manual (README.md and docs/*.md) against the code: links, command examples, generated parts.

* every relative link resolves: the file exists, and a ``#anchor`` is a heading of that page
  (GitHub's slug rules);
* every ``dozervision ...`` example of a ```sh block parses with the CLI's own parser
  (in-process, no subprocess), every ``make`` target named exists in the Makefile, and every
  script or test file a shell example runs exists;
* every ``import`` of a ```python block resolves, and every path (``dozervision/...``,
  ``tests/...``, ``benchmarks/...``, ``include/...``) and dotted name (``dozervision.x.y``) in
  inline code exists;
* the generated parts are identical to their generators' output (the wire-message tables, the
  rig-key table), and the hand-written tables that restate the code (enums, the example frame,
  the line budget, units, cross-key rules) agree with it; the C example compiles and decodes
  the example frame.
"""

from __future__ import annotations

import ast
import contextlib
import importlib
import io
import re
import shlex
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from dozervision import config
from dozervision.cli import COMMAND_MODULES, build_parser
from dozervision.link import protocol as p
from dozervision.link.protocol_docs import message_table_markdown

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]

_FENCE = re.compile(r"^(`{3,}|~{3,})\s*([\w+-]*)")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
_INLINE_CODE = re.compile(r"(`+)(.+?)\1")
_LINK = re.compile(r"\[([^\]]*)\]\(([^)\s]+)\)")
_SHELL_OPERATORS = {"|", "||", "&", "&&", ";"}
_REDIRECTIONS = {">", ">>", "<", "<<", ">&", "&>"}




# --------------------------------------------------------------------------------------------
# Reading the pages
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Block:
    """A fenced code block: its page, the line of its first content line, language, text."""

    page: Path
    line: int
    lang: str
    text: str


@dataclass(frozen=True)
class Page:
    """A markdown page split into prose lines (outside fences, with line numbers) and blocks."""

    path: Path
    prose: tuple[tuple[int, str], ...]
    blocks: tuple[Block, ...]


def read_page(path: Path) -> Page:
    prose: list[tuple[int, str]] = []
    blocks: list[Block] = []
    fence: str | None = None
    lang, start, body = "", 0, []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        match = _FENCE.match(line)
        if fence is None:
            if match:
                fence, lang, start, body = match.group(1), match.group(2), number + 1, []
            else:
                prose.append((number, line))
        elif line.strip().startswith(fence[0] * len(fence)) and not line.strip(fence[0]).strip():
            blocks.append(Block(path, start, lang, "\n".join(body)))
            fence = None
        else:
            body.append(line)
    assert fence is None, f"{path.name}: unclosed code block from line {start - 1}"
    return Page(path, tuple(prose), tuple(blocks))


READ = {path: read_page(path) for path in PAGES}


def github_slug(heading: str) -> str:
    """GitHub's anchor of a heading: its text lower-cased, punctuation dropped, spaces -> '-'."""
    text = _LINK.sub(lambda m: m.group(1), heading)
    text = text.replace("`", "").lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(page: Page) -> set[str]:
    seen: dict[str, int] = {}
    out: set[str] = set()
    for _, line in page.prose:
        match = _HEADING.match(line)
        if not match:
            continue
        slug = github_slug(match.group(2))
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        out.add(slug if count == 0 else f"{slug}-{count}")
    return out


def inline_code(page: Page) -> list[tuple[int, str]]:
    return [(n, m.group(2).strip()) for n, line in page.prose for m in _INLINE_CODE.finditer(line)]


def links(page: Page) -> list[tuple[int, str]]:
    found = []
    for number, line in page.prose:
        without_code = _INLINE_CODE.sub("code", line)
        found += [(number, m.group(2)) for m in _LINK.finditer(without_code)]
    return found


def shell_commands(block: Block) -> list[tuple[int, list[str]]]:
    """The simple commands of a shell block, as words: comments, operators, redirections off."""
    commands = []
    lines = block.text.splitlines()
    number = 0
    while number < len(lines):
        first = number
        text = lines[number]
        while text.endswith("\\") and number + 1 < len(lines):
            number += 1
            text = text[:-1] + " " + lines[number]
        number += 1
        lexer = shlex.shlex(text, posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        words: list[str] = []
        skip_next = False
        for word in lexer:
            if skip_next:
                skip_next = False
            elif word in _REDIRECTIONS:
                skip_next = True
            elif word in _SHELL_OPERATORS:
                if words:
                    commands.append((block.line + first, words))
                words = []
            else:
                words.append(word)
        if words:
            commands.append((block.line + first, words))
    return commands


def _where(page: Path, line: int) -> str:
    return f"{page.relative_to(ROOT)}:{line}"


SHELL = [
    (_where(b.page, line), words)
    for page in READ.values() for b in page.blocks if b.lang in ("sh", "bash", "shell")
    for line, words in shell_commands(b)
]
DOZERVISION = [(where, w[1:]) for where, w in SHELL if w[0] == "dozervision"]
DOZERVISION += [(where, w[3:]) for where, w in SHELL if w[1:3] == ["-m", "dozervision"]]
MAKE = [(where, w[1:]) for where, w in SHELL if w[0] == "make"]
SCRIPTS = [(where, w[1:]) for where, w in SHELL if w[0].endswith("python") and w[1:2] != ["-m"]]
PYTESTS = [(where, w[3:]) for where, w in SHELL if w[0].endswith("python") and w[1:3] ==
           ["-m", "pytest"]]
LINKS = [(_where(page.path, n), page.path, target)
         for page in READ.values() for n, target in links(page)]
INLINE = [(_where(page.path, n), code) for page in READ.values() for n, code in inline_code(page)]
PARSER = build_parser()


# --------------------------------------------------------------------------------------------
# The helpers themselves
# --------------------------------------------------------------------------------------------


def test_github_slug_follows_githubs_rules() -> None:
    assert github_slug("`dozervision calibrate`") == "dozervision-calibrate"
    assert github_slug("Pose log (`dozervision track --log`, CSV)") == (
        "pose-log-dozervision-track---log-csv")
    assert github_slug("Camera file (OpenCV FileStorage YAML, `%YAML:1.0`)") == (
        "camera-file-opencv-filestorage-yaml-yaml10")
    assert github_slug("The publisher: `dozervision.link.serial_link.Link`") == (
        "the-publisher-dozervisionlinkserial_linklink")


def test_shell_commands_split_continuations_operators_and_comments() -> None:
    block = Block(ROOT / "x.md", 10, "sh", "a 'x/*.png' \\\n  --b 1 & # note\nc > out.txt | d")
    assert shell_commands(block) == [(10, ["a", "x/*.png", "--b", "1"]), (12, ["c"]),
                                     (12, ["d"])]


def test_the_examples_were_found() -> None:
    # a broken extractor would make every parametrised test below pass vacuously
    assert len(DOZERVISION) >= 30
    assert {w[0] for _, w in DOZERVISION} >= set(COMMAND_MODULES)
    assert len(LINKS) >= 40 and len(MAKE) >= 3


def test_a_wrong_example_fails_to_parse() -> None:
    assert _parse_error(["track", "--source", "0", "--no-such-option"]) is not None
    assert _parse_error(["calibrate", "--pattern", "9x6", "-o", "x.yaml", "a.png"]) is not None
    assert _parse_error(["track", "--source", "0"]) is None


# --------------------------------------------------------------------------------------------
# Links and references
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("where", "page", "target"), LINKS, ids=[x[0] for x in LINKS])
def test_link_resolves(where: str, page: Path, target: str) -> None:
    if re.match(r"^[a-z]+:", target):
        return  # an absolute URL
    path, _, anchor = target.partition("#")
    file = (page.parent / path).resolve() if path else page
    assert file.exists(), f"{where}: {target}: no such file"
    if anchor:
        assert file.suffix == ".md", f"{where}: {target}: an anchor into a file that is not a page"
        known = anchors(READ.get(file) or read_page(file))
        assert anchor in known, f"{where}: {target}: no such heading in {file.name}"


_PATH = re.compile(r"^(dozervision|tests|benchmarks|include)/[\w./-]*$")
_DOTTED = re.compile(r"^dozervision(\.\w+)+(\([^()]*\))?$")
REFERENCES = [(where, code) for where, code in INLINE if _PATH.match(code) or _DOTTED.match(code)]


@pytest.mark.parametrize(("where", "code"), REFERENCES, ids=[x[0] for x in REFERENCES])
def test_code_reference_exists(where: str, code: str) -> None:
    if _PATH.match(code):
        assert (ROOT / code).exists(), f"{where}: {code}: no such file"
        return
    _resolve(code.partition("(")[0], where)


def _resolve(dotted: str, where: str) -> object:
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj: object = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for name in parts[cut:]:
            assert hasattr(obj, name), f"{where}: {dotted}: no {name} in {obj!r}"
            obj = getattr(obj, name)
        return obj
    raise AssertionError(f"{where}: {dotted}: cannot be imported")


INLINE_COMMANDS = [(where, code.split()) for where, code in INLINE
                   if code.startswith("dozervision ") and len(code.split()) > 1]


@pytest.mark.parametrize(("where", "words"), INLINE_COMMANDS, ids=[x[0] for x in INLINE_COMMANDS])
def test_inline_command_names_a_command(where: str, words: list[str]) -> None:
    name = words[1]
    if name.isupper() or name.startswith("-"):
        return  # a placeholder (`dozervision COMMAND --help`) or a top-level option
    assert name in COMMAND_MODULES, f"{where}: `{' '.join(words)}`: no command {name!r}"


INLINE_MAKE = [(where, code.split()[1:]) for where, code in INLINE if code.startswith("make ")]


# --------------------------------------------------------------------------------------------
# Command examples
# --------------------------------------------------------------------------------------------


def _parse_error(words: list[str]) -> str | None:
    """The parser's error message for ``words``, or None if they parse (or ask for help)."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            PARSER.parse_args(words)
    except SystemExit as exc:
        if exc.code not in (0, None):
            return err.getvalue().strip().splitlines()[-1]
    return None


@pytest.mark.parametrize(("where", "words"), DOZERVISION, ids=[x[0] for x in DOZERVISION])
def test_command_example_parses(where: str, words: list[str]) -> None:
    error = _parse_error(words)
    assert error is None, f"{where}: dozervision {shlex.join(words)}: {error}"


def _make_targets() -> set[str]:
    text = (ROOT / "Makefile").read_text()
    return set(re.findall(r"^([A-Za-z][\w.-]*)\s*:(?!=)", text, flags=re.MULTILINE))


@pytest.mark.parametrize(("where", "targets"), MAKE + INLINE_MAKE,
                         ids=[x[0] for x in MAKE + INLINE_MAKE])
def test_make_target_exists(where: str, targets: list[str]) -> None:
    missing = set(targets) - _make_targets()
    assert not missing, f"{where}: make {' '.join(targets)}: no target {sorted(missing)}"


@pytest.mark.parametrize(("where", "words"), SCRIPTS + PYTESTS,
                         ids=[x[0] for x in SCRIPTS + PYTESTS])
def test_script_example_exists(where: str, words: list[str]) -> None:
    files = [w.partition("::")[0] for w in words if w.endswith(".py") or "::" in w]
    assert files, f"{where}: no script in {words}"
    for file in files:
        assert (ROOT / file).is_file(), f"{where}: {file}: no such file"


PYTHON_BLOCKS = [b for page in READ.values() for b in page.blocks if b.lang == "python"]


@pytest.mark.parametrize("block", PYTHON_BLOCKS,
                         ids=[_where(b.page, b.line) for b in PYTHON_BLOCKS])
def test_python_example_imports_resolve(block: Block) -> None:
    tree = ast.parse(block.text)
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            module = importlib.import_module(node.module)
            for alias in node.names:
                assert hasattr(module, alias.name), (
                    f"{_where(block.page, block.line)}: no {alias.name} in {node.module}")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                importlib.import_module(alias.name)


# --------------------------------------------------------------------------------------------
# Generated parts and tables restating the code
# --------------------------------------------------------------------------------------------


def _text(name: str) -> str:
    return (DOCS / name).read_text(encoding="utf-8")


def test_wire_protocol_page_carries_the_generated_message_tables() -> None:
    assert message_table_markdown().strip() in _text("wire-protocol.md")


def test_rig_config_page_carries_the_generated_key_table() -> None:
    assert config.rig_keys_markdown().strip() in _text("rig-config.md")


def _section(text: str, heading: str) -> str:
    """The text under ``heading`` (a whole heading line) up to the next heading of any level."""
    lines = text.splitlines()
    start = lines.index(heading) + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("#")), len(lines))
    return "\n".join(lines[start:end])


@pytest.mark.parametrize("enum", [p.Node, p.RigState, p.PoseStatus, p.HeightStatus,
                                  p.StepStatus, p.ScanCommand, p.ScanMode, p.NackReason,
                                  p.ProfileValid])
def test_wire_protocol_enum_tables_match_the_enums(enum: type) -> None:
    section = _section(_text("wire-protocol.md"), f"### `{enum.__name__}`")
    rows = re.findall(r"^\| (\d+) \| `(\w+)` \|", section, flags=re.MULTILINE)
    assert [(int(v), n) for v, n in rows] == [(int(m), m.name) for m in enum]


def test_wire_protocol_example_frame_is_what_the_encoder_sends() -> None:
    text = _text("wire-protocol.md")
    msg, seq = p.StepReq(scan_id=7, frame_index=3, target_position_usteps=6), 3
    body = bytes([msg.MSG_ID]) + seq.to_bytes(2, "little") + msg.pack()
    crc = p.frame_crc(msg.SCHEMA, body)
    assert crc == p.crc32c(bytes([msg.SCHEMA]) + body)

    def shown(data: bytes) -> str:
        return "`" + data.hex(" ").upper() + "`"

    assert shown(msg.pack()) in text
    assert shown(body) in text
    assert f"0x{crc:08X}, sent as {shown(crc.to_bytes(4, 'little'))}" in text
    assert f"schema byte 0x{msg.SCHEMA:02X}" in text
    assert shown(p.encode(msg, seq)) in text
    assert p.decode(p.encode(msg, seq)) == p.Frame(msg, seq)
    layout = "STEP_REQ uint16_t scan_id uint16_t frame_index int32_t target_position_usteps "
    assert f"`{layout}` and the\n  byte 0x{msg.SCHEMA:02X}" in text
    fields = [(f.name, f.wire_type) for f in p.StepReq.FIELDS]
    assert p.schema_byte("STEP_REQ", fields) == msg.SCHEMA
    assert p.crc32c(b"123456789") == 0xE3069283 and "0xE3069283" in text


def test_serial_link_budget_table_matches_the_protocol() -> None:
    section = _section(_text("serial-link.md"), "## The line's budget")
    rows = re.findall(r"^\| (\w+) \| ([\w>-]+) \| (\d+) \| ([\d.]+) \| (\d+) \|", section,
                      flags=re.MULTILINE)
    expected = [
        (c.NAME, c.DIRECTION, str(p.frame_size(c)),
         f"{p.frame_size(c) * p.BITS_PER_BYTE_8N1 / p.BAUD * 1e3:.2f}", f"{p.max_rate_hz(c):.0f}")
        for _, c in sorted(p.MESSAGES.items())
    ]
    assert rows == expected


def test_rig_config_page_lists_the_units_and_the_cross_key_rules() -> None:
    text = _text("rig-config.md")
    for name, dim in config.DIMENSIONS.items():
        assert f"| {name} | {', '.join(dim.units)} | {dim.canonical} |" in text
    rules = re.findall(r"^\| `\[(\w+)\] (\w+)` (<=?) `\[(\w+)\] (\w+)` \|$", text,
                       flags=re.MULTILINE)
    assert [config.CrossCheck(*r) for r in rules] == list(config.CROSS_CHECKS)


_C_MAIN = r"""
#include <stdio.h>
int main(void)
{
    static const uint8_t wire[] = {@WIRE_BYTES@};
    uint8_t body[DV_MAX_BODY_SIZE], out[DV_MAX_WIRE_SIZE];
    size_t len = 0, i, n;
    int frames = 0;
    dv_step_req_t req;
    for (i = 0; i < sizeof wire; i++)
        frames += dv_receive(wire[i], body, &len);
    memcpy(&req, body + DV_HEADER_SIZE, sizeof req);
    printf("%d %u %u %u %ld\n", frames, body[0], req.scan_id, req.frame_index,
           (long)req.target_position_usteps);
    n = answer_step(&req, DV_STEP_STATUS_OK, req.target_position_usteps, out);
    for (i = 0; i < n; i++)
        printf("%02x", out[i]);
    printf("\n");
    return 0;
}
"""


def test_c_example_compiles_and_decodes_the_example_frame(tmp_path: Path) -> None:
    cc = shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (cc)")
    (block,) = [b for b in READ[DOCS / "wire-protocol.md"].blocks if b.lang == "c"]
    msg = p.StepReq(7, 3, 6)
    # garbage first: the receiver must drop it up to the first delimiter
    wire = b"\x13\x37" + p.encode(msg, 3)
    source = tmp_path / "example.c"
    source.write_text(block.text + _C_MAIN.replace("@WIRE_BYTES@", ", ".join(map(str, wire))))
    exe = tmp_path / "example"
    build = subprocess.run(
        [cc, "-std=c11", "-Wall", "-Wextra", "-Werror", "-pedantic", f"-I{ROOT / 'include'}",
         str(source), "-o", str(exe)], capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    out = subprocess.run([str(exe)], capture_output=True, text=True, timeout=30).stdout.split()
    assert out[:5] == ["1", str(p.StepReq.MSG_ID), "7", "3", "6"]
    assert p.decode(bytes.fromhex(out[5])) == p.Frame(p.StepDone(7, 3, p.StepStatus.OK, 6), 0)
