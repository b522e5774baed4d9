"""The README's Python examples run as written and print what they claim."""

import re
from pathlib import Path

import pytest

README = (Path(__file__).resolve().parent.parent / "README.md").read_text()
EXAMPLES = dict(re.findall(r"<!-- example: (\w+) -->\n```python\n(.*?)```", README, flags=re.S))

# what each example prints, and the bound its number must stay below: a new example needs an entry here
CHECKS = {
    "api": (r"^mean keypoint error ([0-9.]+) mm", 2.0),  # mm, 8 frames of the wave at 4 mm voxels
    # the refiner from rough starts: all 8 frames converge, mean keypoint error in mm
    "api-refiner": (r"refiner: 8 of 8 converged, mean keypoint error ([0-9.]+) mm", 2.0),
    "files": (r"carved: mean keypoint error ([0-9.]+) mm", 10.0),  # mm, a 4-camera hull of 96 px images
    "model": (r"tensor\(([0-9.e+-]+)\)", 1e-4),  # m, keypoints of the fitted poses
    "init": (r"worst frame ([0-9.]+) mm", 10.0),  # mm, 2 prior poses of any orientation, 5 mm voxels
    "labels": (r"keypoint label error ([0-9.e+-]+) m", 1e-5),  # m, stored keypoints against the stored hand
    # mm, an 8-camera hull of a closing fist (160 px): hull-aware with the low-lag stop, and with digit restarts
    "hull": (r"^hull-aware, low-lag: mean keypoint error ([0-9.]+) mm", 4.0),
    "hull-restarts": (r"^with digit restarts: mean keypoint error ([0-9.]+) mm", 4.0),
}


def test_readme_has_examples():
    assert {"api", "files", "model", "labels"} <= EXAMPLES.keys()


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_readme_example_runs(name, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # examples that write files write them here
    exec(compile(EXAMPLES[name], f"README:{name}", "exec"), {})
    out = capsys.readouterr().out
    assert name in CHECKS, f"README example {name!r}: say in CHECKS what it prints"
    for key in [k for k in CHECKS if k == name or k.startswith(f"{name}-")]:  # "api-refiner": a second line
        pattern, bound = CHECKS[key]
        found = re.search(pattern, out, flags=re.M)
        assert found, f"README example {name!r} printed {out!r}"
        assert float(found.group(1)) < bound
