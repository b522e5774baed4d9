"""The README and the docs pages: their Python examples run as written and print what they claim; the README is
the short front door and every link of it and of the docs resolves."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = {"README": ROOT / "README.md", **{f"docs/{p.stem}": p for p in sorted((ROOT / "docs").glob("*.md"))}}
EXAMPLE = re.compile(r"<!-- example: ([\w-]+) -->\n```python\n(.*?)```", flags=re.S)


def _examples() -> dict[str, tuple[str, str]]:
    """``{name: (page, code)}`` of every marked example of every page; a name is used once over all pages."""
    out: dict[str, tuple[str, str]] = {}
    for page, path in PAGES.items():
        for name, code in EXAMPLE.findall(path.read_text()):
            assert name not in out, f"example {name!r} is in both {out[name][0]} and {page}"
            out[name] = (page, code)
    return out


EXAMPLES = _examples()

# what each example prints, and the bound its number must stay below: a new example needs an entry here
CHECKS = {
    "api": (r"^mean keypoint error ([0-9.]+) mm", 2.0),  # mm, 8 frames of the wave at 4 mm voxels
    # the refiner from rough starts: all 8 frames converge, none lost, mean keypoint error in mm
    "api-refiner": (r"refiner: 8 of 8 converged, 0 lost, mean keypoint error ([0-9.]+) mm", 2.0),
    "files": (r"carved: mean keypoint error ([0-9.]+) mm", 10.0),  # mm, a 4-camera hull of 96 px images
    "model": (r"tensor\(([0-9.e+-]+)\)", 1e-4),  # m, keypoints of the fitted poses
    "init": (r"worst frame ([0-9.]+) mm", 10.0),  # mm, 2 prior poses of any orientation, 5 mm voxels
    "labels": (r"keypoint label error ([0-9.e+-]+) m", 1e-5),  # m, stored keypoints against the stored hand
    # mm, an 8-camera hull of a closing fist (160 px): hull-aware with the low-lag stop, and with digit restarts
    "hull": (r"^hull-aware, low-lag: mean keypoint error ([0-9.]+) mm", 4.0),
    "training": (r"(\d+) joints outside the limits", 1),  # docs/training.md: poses of a 4-hypothesis head
    "hull-restarts": (r"^with digit restarts: mean keypoint error ([0-9.]+) mm", 4.0),
    # mm, the worst length or radius of a randomly scaled hand calibrated from the default one (6.19 mm before)
    "calibration": (r"-> ([0-9.]+) mm off", 2.0),
    # docs/likelihood.md: fits from the truth are not lost, fits left 1 m from the voxels are (quality below 0.4)
    "likelihood": (r"^from the truth: quality [0-9.]+, lost (\d+) of 4", 1),
    "likelihood-far": (r"^from 1 m away: quality ([0-9.]+), lost 4 of 4", 0.4),
}


def test_every_page_example_is_checked():
    assert {"api", "files", "model", "labels"} <= EXAMPLES.keys()
    assert EXAMPLES["api"][0] == "README"  # the front door shows the API
    unchecked = [n for n in EXAMPLES if n not in CHECKS]
    assert not unchecked, f"examples without an entry in CHECKS (what they print): {unchecked}"


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_page_example_runs(name, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # examples that write files write them here
    page, code = EXAMPLES[name]
    exec(compile(code, f"{page}:{name}", "exec"), {})
    out = capsys.readouterr().out
    for key in [k for k in CHECKS if k == name or k.startswith(f"{name}-")]:  # "api-refiner": a second line
        pattern, bound = CHECKS[key]
        found = re.search(pattern, out, flags=re.M)
        assert found, f"{page} example {name!r} printed {out!r}"
        assert float(found.group(1)) < bound


def test_readme_is_the_short_front_door():
    text = PAGES["README"].read_text()
    assert len(text.splitlines()) <= 250
    lines = text.splitlines()
    quick = lines.index("## Quick start")
    assert "bash scripts/setup.sh && .venv/bin/torchhand demo" in "\n".join(lines[quick : quick + 10])
    assert '.venv/bin/python -m pytest -m "not slow" -q' in "\n".join(lines[quick : quick + 15])
    headings = [ln for ln in lines if ln.startswith("## ")]
    assert headings.index("## Python API") <= 3  # the API comes second or third, not eighth
    linked = set(re.findall(r"\]\((docs/[\w-]+\.md)\)", text))
    assert len(linked) >= 3
    assert "](docs/viewer.png)" in text


@pytest.mark.parametrize("page", sorted(PAGES))
def test_links_resolve(page):
    """Every relative link and image of a page names a file that exists (anchors and web links aside)."""
    path = PAGES[page]
    missing = []
    for target in re.findall(r"\]\(([^)\s]+)\)", path.read_text()):
        if "://" in target or target.startswith("#"):
            continue
        if not (path.parent / target.split("#")[0]).exists():
            missing.append(target)
    assert not missing, f"{page}: links to missing files {missing}"


def test_every_docs_page_is_reachable_from_the_readme():
    readme = PAGES["README"].read_text()
    unlinked = [p for p in PAGES if p.startswith("docs/") and f"]({p}.md)" not in readme]
    assert not unlinked, f"docs pages the README does not link: {unlinked}"
