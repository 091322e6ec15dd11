"""`kalm distill` end to end on synthetic demo bags, and its one-line errors."""

import json

import pytest

from kalm_cell.cli import main
from tests.kalm_perception.demo_bags import write_demo_bags


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    folder = tmp_path_factory.mktemp("demos")
    write_demo_bags(folder)
    return folder


def test_distill_writes_a_skill_from_bags(bags, tmp_path, capsys):
    out = tmp_path / "skills" / "drawer"
    code = main(["distill", "--task", "open the drawer", "--demos", str(bags), "--out", str(out),
                 "--ee-pose-topic", "/ee_pose"])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "keypoints from" in printed.out and str(out / "report.md") in printed.out
    metadata = json.loads((out / "skill.json").read_text())
    assert metadata["num_keypoints"] == 8 and metadata["num_demos"] == 4
    assert metadata["backends"] == {"vlm": "offline", "segmenter": "offline", "features": "xfeat"}
    assert set(metadata["timings_s"]) >= {"propose", "segment", "sample", "reference", "verify"}
    assert "distill" in printed.err  # the tqdm progress bar


@pytest.mark.parametrize("extra, message", [
    (["--features", "sift"], "unknown feature backend 'sift'"),
    (["--vlm", "gpt"], "unknown proposal backend 'gpt'"),
    (["--camera-pose", "1 2 3"], "expected 7 numbers"),
    (["--color-topic", "/nope"], "topic '/nope' is not in the bag"),
])
def test_bad_arguments_are_one_line_errors(bags, tmp_path, capsys, extra, message):
    code = main(["distill", "--task", "t", "--demos", str(bags), "--out", str(tmp_path / "s")] + extra)
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and "Traceback" not in err
