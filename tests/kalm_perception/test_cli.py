"""`kalm distill` end to end on synthetic demo bags, its one-line errors, and an existing skill kept unless
--overwrite."""

import json
import re

import pytest

from kalm_cell.cli import main
from kalm_policy.base import KEYPOINT_SET_KEY, checkpoint_path, keypoint_set_hash
from kalm_policy.config import PolicyError
from kalm_policy.registry import load_policy
from kalm_policy.replay import ReplayPolicy
from tests.kalm_perception.demo_bags import write_demo_bags
from tests.kalm_policy.test_train import TINY, demo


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
    # each stage's start on a line of its own, and the bar says the round, its stage and the time left
    assert "distill: propose: round 1 (seed " in printed.err and "distill: verify: fusing demo " in printed.err
    assert re.search(r"round 1 of up to 4, stage 4/5 verify, \d+:\d\d in the round, (about \d+:\d\d left if it "
                     r"passes|estimating the time left)", printed.err), printed.err[-2000:]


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


def test_distill_replaces_a_skill_only_with_overwrite_and_retires_its_checkpoint(bags, tmp_path, capsys):
    out = tmp_path / "drawer"
    command = ["distill", "--task", "open the drawer", "--out", str(out), "--ee-pose-topic", "/ee_pose", "--demos"]
    assert main(command + [str(bags / f"demo{k}") for k in range(3)]) == 0, capsys.readouterr().err
    trained = ReplayPolicy.train([demo("pull")], TINY).policy
    trained.metadata[KEYPOINT_SET_KEY] = keypoint_set_hash(out)  # what `kalm train` records
    trained.save(checkpoint_path(out))
    assert load_policy(out).keypoint_count == 4
    keypoints = (out / "keypoints.npz").read_bytes()
    capsys.readouterr()

    assert main(command + [str(bags)]) == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1] == (f"kalm distill: error: {out / 'keypoints.npz'} already exists: pass --overwrite "
                                    "to replace the skill (its files are kept as *.bak)")
    assert "Traceback" not in err
    assert (out / "keypoints.npz").read_bytes() == keypoints and not (out / "keypoints.npz.bak").exists()

    assert main(command + [str(bags), "--overwrite"]) == 0, capsys.readouterr().err
    assert json.loads((out / "skill.json").read_text())["num_demos"] == 4
    assert json.loads((out / "skill.json.bak").read_text())["num_demos"] == 3
    assert (out / "keypoints.npz.bak").read_bytes() == keypoints
    with pytest.raises(PolicyError, match=rf"{checkpoint_path(out)} was trained for another keypoint set: "
                                          rf"{out / 'keypoints.npz'} holds another .* `kalm train {out} --overwrite`"):
        load_policy(out)
