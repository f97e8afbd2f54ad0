"""The repository's text stands alone: no machine paths, no references outside it, no narration.

Every tracked text file is read (``git ls-files``). A user of the repository has neither the
machine it was built on nor any folder beside it, so an absolute path such as ``/home/<user>/...``
or a citation of ``../shared/...`` is a dead end for them; and the text speaks of the software,
not of how its making was organised. The patterns are deliberately narrow (whole phrases), so that
ordinary words such as an ONNX Runtime ``InferenceSession``, a session-scoped fixture or a test
helper module never fire. Citations of ``docs/design.md §N`` must name a section that exists, and
relative links in the Markdown pages must point at files that exist.
"""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
THIS_FILE = Path(__file__).resolve().relative_to(ROOT).as_posix()
TEXT_SUFFIXES = {".md", ".py", ".yaml", ".yml", ".toml", ".sh", ".cff", ".txt", ".cfg", ".c", ".ini"}
TEXT_NAMES = {"Makefile", "LICENSE", "run"}

# A machine location: the path starts a token (not the tail of a URL or of a relative path).
ABSOLUTE_PATH = re.compile(r"(?<![\w.~/-])/(?:root|home|work|tmp|Users)/")
OUTSIDE_REFERENCE = re.compile(
    r"\.\./(?:shared|design)\b"
    r"|(?<![\w/.-])(?:design/)?(?:network|nocs|architecture|ecosystem)\.md\b"  # design notes kept outside it
)
NARRATION = re.compile(
    r"\b(?:previous|earlier|prior|later) sessions?\b"
    r"|\bproject'?s sessions\b"
    r"|\bsession that wrote\b"
    r"|\bhelper[- ]runs?\b"
    r"|\bhelpers? (?:ran|measured|wrote)\b"
    r"|\bthe team'?s\b"
    r"|\bour team\b"
    r"|\b(?:study|job|run|benchmark)s? (?:was|were) paused\b"
    r"|\bfor the record\b"
    r"|\bthe lead(?:'s| measured| ran| merged)\b"
    r"|\bengineers? (?:ran|measured|added|merged|wrote)\b"
    r"|\blent to\b"
    r"|[\"']not drawn[\"']"
    r"|\bdevice (?:tool|time)\b",
    re.IGNORECASE,
)
DESIGN_CITATION = re.compile(r"docs/design\.md §(\d+(?:\.\d+)?)")
DESIGN_HEADING = re.compile(r"^#{2,3} (\d+(?:\.\d+)?)\.? ", re.MULTILINE)
MARKDOWN_LINK = re.compile(r"\]\(([^)\s#]+)(?:#[^)\s]*)?\)")


def tracked_text_files() -> list[str]:
    try:
        listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: the tracked files cannot be listed")
    names = [name for name in listed.decode().split("\0") if name]
    return [name for name in names
            if (Path(name).suffix in TEXT_SUFFIXES or Path(name).name in TEXT_NAMES) and name != THIS_FILE]


def offending_lines(text: str, pattern: re.Pattern) -> list[str]:
    return [f"{number}: {line.strip()}" for number, line in enumerate(text.splitlines(), 1) if pattern.search(line)]


def scan(pattern: re.Pattern) -> dict[str, list[str]]:
    found = {}
    for name in tracked_text_files():
        path = ROOT / name
        if not path.is_file():  # deleted in the work tree but still tracked
            continue
        hits = offending_lines(path.read_text(encoding="utf-8", errors="replace"), pattern)
        if hits:
            found[name] = hits
    return found


def test_the_listing_covers_the_repository_text():
    names = tracked_text_files()
    for expected in ("README.md", "Makefile", "pyproject.toml", "docs/design.md", "src/hspose/__init__.py"):
        assert expected in names


@pytest.mark.parametrize("line", [
    "git clone /work/main /tmp/demo_fresh && cd /tmp/demo_fresh",
    "cached in /root/.cache/hspose",
    "see /home/user/HS-Pose/README.md",
])
def test_absolute_paths_are_caught(line):
    assert ABSOLUTE_PATH.search(line)


@pytest.mark.parametrize("line", [
    "with tempfile.TemporaryDirectory() as folder:",
    "cached under ~/.cache/hspose",
    "https://github.com/home/work/tree",
    "runs/demo/eval/overlays/",
    "`/usr/bin/time -v make demo`",
])
def test_ordinary_paths_pass(line):
    assert not ABSOLUTE_PATH.search(line)


@pytest.mark.parametrize("line", [
    "Tests never read `../shared/`.",
    "It follows ../design/network.md §1 and §5",
    "Training samples follow network.md §3.2.",
    "(design/nocs.md §1.2: depth = 256·G + R)",
])
def test_outside_references_are_caught(line):
    assert OUTSIDE_REFERENCE.search(line)


@pytest.mark.parametrize("line", [
    "Training samples follow docs/design.md §3.2.",
    "[docs/results-synthetic.md](docs/results-synthetic.md)",
    "see docs/nocs.md for the layout",
])
def test_repository_references_pass(line):
    assert not OUTSIDE_REFERENCE.search(line)


@pytest.mark.parametrize("line", [
    "proven equal to the official network on the team's parity vectors",
    "with nothing else running (the background study was paused)",
    "The earlier helper-run measurements under load 10-12 (kept for the record) were:",
    "the same recipe, helper run on an earlier commit",
    "The study's data were generated in an earlier session with the same generator",
    "no GPU has been lent to this project's sessions so far",
    "the lead measured ~0.42 s per step on a quiet machine",
    "(the device tool's status said \"not drawn\")",
])
def test_narration_is_caught(line):
    assert NARRATION.search(line)


@pytest.mark.parametrize("line", [
    "session = onnxruntime.InferenceSession(str(path))",
    '@pytest.fixture(scope="session")',
    "from engine_helpers import tiny_overrides",
    "Helpers shared by the loss terms: symmetry masks, canonical points.",
    "train.out_dir holds an earlier run: move it aside",
    "the prediction is recorded in the JSON",
    "a single-batch fit leads to a clear error",
    "Edges with an endpoint at z <= 0 are not drawn.",
])
def test_ordinary_words_pass(line):
    assert not NARRATION.search(line)


def test_no_tracked_text_holds_an_absolute_machine_path():
    assert scan(ABSOLUTE_PATH) == {}


def test_no_tracked_text_points_outside_the_repository():
    assert scan(OUTSIDE_REFERENCE) == {}


def test_no_tracked_text_narrates_how_the_work_was_organised():
    assert scan(NARRATION) == {}


def test_design_citations_name_existing_sections():
    sections = set(DESIGN_HEADING.findall((ROOT / "docs" / "design.md").read_text(encoding="utf-8")))
    missing = {}
    for name in tracked_text_files():
        path = ROOT / name
        if not path.is_file():
            continue
        cited = set(DESIGN_CITATION.findall(path.read_text(encoding="utf-8", errors="replace")))
        if cited - sections:
            missing[name] = sorted(cited - sections)
    assert missing == {}


def test_markdown_links_point_at_existing_files():
    broken = {}
    for name in tracked_text_files():
        if not name.endswith(".md"):
            continue
        page = ROOT / name
        if not page.is_file():
            continue
        targets = MARKDOWN_LINK.findall(page.read_text(encoding="utf-8"))
        dead = [t for t in targets if "://" not in t and not t.startswith("mailto:")
                and not (page.parent / t).exists()]
        if dead:
            broken[name] = dead
    assert broken == {}


def test_readme_keeps_the_two_quick_start_commands():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    quick_start = readme[readme.index("## Quick start"):]
    quick_start = quick_start[:quick_start.index("\n## ", 1)]
    assert "make demo" in quick_start and "make test" in quick_start
