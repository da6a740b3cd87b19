import itertools
import json
from pathlib import Path

import pytest
from conftest import write_star

from dygenc.cli import main
from dygenc.sample.star import NOVEL_SPLITS as NOVEL

PROJECT_PARAMS = Path(__file__).resolve().parents[1] / "params.yaml"
OUTPUT_SPLITS = {
    "train",
    "val",
    "test",
    "test_agqa",
    "test_episodes",
    "test_novel_phrasing",
    "test_novel_rooms",
    *NOVEL,
}


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    assert (
        main(
            [
                "sample",
                str(root / "data"),
                "-S",
                "sample.train_questions=40",
                "-S",
                "sample.val_questions=20",
                "-S",
                "sample.test_questions=20",
                "-S",
                "sample.novel_questions=8",
                "-S",
                "sample.agqa_train_questions=32",
                "-S",
                "sample.agqa_test_questions=16",
                "-S",
                "sample.episode_train_questions=32",
                "-S",
                "sample.episode_test_questions=16",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "prepare",
                "-S",
                "prepare.dataset=star",
                "--raw",
                str(root / "data"),
                "--out",
                str(root / "shards"),
                "--metrics",
                str(root / "prepare.json"),
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "embed",
                "--shards",
                str(root / "shards"),
                "--out",
                str(root / "emb"),
                "--metrics",
                str(root / "embed.json"),
            ]
        )
        == 0
    )
    return root


def test_prepare_writes_split_shards_and_stats(pipeline):
    stats = json.loads((pipeline / "prepare.json").read_text())
    assert set(stats) == OUTPUT_SPLITS
    # train and val mix the STAR-format sample with the AGQA-format one in data/agqa and the episodes in
    # data/episodes; test is STAR's alone
    assert stats["train"]["source"] == "train + agqa/train + episodes/train"
    assert stats["val"]["source"] == "val + agqa/train + episodes/train"
    # STAR's train and val, AGQA's train, the episodes' train (the sparse episodes ask no question about
    # relations: fewer than sample.episode_train_questions)
    episode_lines = (pipeline / "data" / "episodes" / "train.jsonl").read_text().splitlines()
    episode_questions = sum(len(json.loads(line)["qa"]) for line in episode_lines)
    assert 0 < episode_questions < 32
    assert stats["train"]["questions"] + stats["val"]["questions"] == 40 + 20 + 32 + episode_questions
    assert (
        stats["test"]["questions"] == 20
        and stats["test_agqa"]["questions"] == stats["test_episodes"]["questions"] == 16
    )
    assert stats["test_novel_objects"]["questions"] == stats["test_novel_verbs"]["questions"] == 8
    # the new rooms in STAR's forms and in AGQA's families over episodes
    assert stats["test_novel_rooms"]["source"] == "test_novel_rooms + episodes/test_novel_rooms"
    assert stats["test_novel_rooms"]["questions"] == 8 + 8
    assert stats["test_novel_objects"]["max_graphs_cap"] is None  # test splits are never capped
    assert stats["train"]["duplicate_frames"] > 0 and stats["train"]["max_graphs_cap"] == 60
    assert stats["val"]["max_graphs_cap"] == 60 and stats["test"]["max_graphs_cap"] is None
    assert json.loads((pipeline / "shards" / "stats.json").read_text()) == stats


def split_members(shards):
    """Per split folder: its videos (an episode id up to "#") and its question ids."""
    from dygenc.data.shards import iter_episodes, split_dirs

    out = {}
    for split_dir in split_dirs(shards):
        episodes = [e for e, _ in iter_episodes(split_dir)]
        videos = {e.episode_id.split("#")[0] for e in episodes}
        out[split_dir.name] = (videos, [q.question_id for e in episodes for q in e.questions])
    return out


def assert_disjoint(members):
    for a in members:
        for b in members:
            if a < b:
                assert not members[a][0] & members[b][0], f"{a} and {b} share videos"
                assert not set(members[a][1]) & set(members[b][1]), f"{a} and {b} share question ids"


def test_the_splits_share_no_video_and_no_question(pipeline):
    members = split_members(pipeline / "shards")
    assert set(members) == OUTPUT_SPLITS
    # test_novel_phrasing asks test_agqa's questions about the same videos in held-out wordings
    reworded = members.pop("test_novel_phrasing")
    assert reworded[0] == members["test_agqa"][0] and len(reworded[1]) == len(members["test_agqa"][1])
    assert_disjoint(members)


def test_val_can_be_a_video_level_share_of_the_raw_train_split(pipeline, tmp_path):
    """STAR's and AGQA's layout: val carved from train by video, test from another raw split."""
    out = tmp_path / "shards"
    argv = ["prepare", "-S", "prepare.splits={train: train, val: train, test: val}", "-S", "prepare.val_fraction=0.3"]
    argv += ["-S", "prepare.also={}"]
    assert main([*argv, "--raw", str(pipeline / "data"), "--out", str(out), "--metrics", str(tmp_path / "p.json")]) == 0
    members = split_members(out)
    assert_disjoint(members)
    stats = json.loads((tmp_path / "p.json").read_text())
    assert stats["train"]["questions"] + stats["val"]["questions"] == 40  # the raw train split, all of it
    assert 0 < stats["val"]["questions"] < 20 and stats["test"]["questions"] == 20
    assert (stats["train"]["source"], stats["val"]["source"], stats["test"]["source"]) == ("train", "train", "val")
    # the share is fixed by the video: a second run routes every video the same way
    assert main([*argv, "--raw", str(pipeline / "data"), "--out", str(tmp_path / "again")]) == 0
    assert split_members(tmp_path / "again") == members


def test_embed_encodes_each_distinct_string_once(pipeline):
    stats = json.loads((pipeline / "embed.json").read_text())
    assert stats["encoder_calls"] <= 1 and stats["dim"] == 384
    assert stats["distinct_texts"] < stats["label_occurrences"]
    meta = json.loads((pipeline / "emb" / "texts.json").read_text())
    assert len(meta["texts"]) == stats["distinct_texts"] and "person" in meta["texts"]


def test_inspect_prints_every_episode_after_preprocessing(pipeline, capsys):
    assert main(["inspect", str(pipeline / "shards" / "test"), "--format", "jsonl"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert sum(len(e["qa"]) for e in lines) == 20
    episode = lines[0]
    frame = episode["frames"][0]
    assert {"frame_id", "t", "t_norm", "nodes", "edges"} <= set(frame)
    assert frame["t_norm"] == 0.0 and episode["frames"][-1]["t_norm"] == 1.0
    assert {"id", "label"} == set(frame["nodes"][0]) and {"source", "target", "label"} == set(frame["edges"][0])
    qa = episode["qa"][0]
    assert qa["type"] in {"Interaction", "Sequence", "Prediction", "Feasibility"}
    assert qa["answer"] == qa["answer"].lower() and not qa["answer"].startswith("the ")
    assert len(qa["choices"]) == 4 and qa["answer"] in qa["choices"]


def test_bad_raw_input_exits_non_zero_naming_the_file_and_writes_nothing(tmp_path, capsys):
    root = write_star(tmp_path / "raw")
    (root / "STAR_train.json").write_text("[{")
    out = tmp_path / "shards"
    assert (
        main(
            [
                "prepare",
                "-S",
                "prepare.dataset=star",
                "-S",
                "prepare.splits={train: train}",
                "-S",
                "prepare.also={}",
                "--raw",
                str(root),
                "--out",
                str(out),
            ]
        )
        == 2
    )
    assert "STAR_train.json: malformed JSON" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob(".shards*"))


def test_bad_params_are_refused_with_the_valid_choices(tmp_path, capsys):
    import yaml

    params = tmp_path / "params.yaml"
    values = yaml.safe_load(PROJECT_PARAMS.read_text())
    values["model"]["variant"] = "fancy"
    params.write_text(yaml.safe_dump(values))
    argv = [
        "--params",
        str(params),
        "train",
        "--shards",
        str(tmp_path),
        "--embeddings",
        str(tmp_path),
        "--out",
        str(tmp_path / "m"),
    ]
    assert main(argv) == 2
    assert "model.variant='fancy' is not valid; choose one of: dygenc, full_text, zero_shot, question_only" in (
        capsys.readouterr().err
    )
    pooling = ["-S", "model.gnn.pooling=max", "-S", "model.gnn.question_prize=false"]
    assert main(["--params", str(PROJECT_PARAMS), "train", *pooling, *argv[3:]]) == 2
    assert "model.gnn.pooling='max' is not valid; choose one of: mean, attention" in capsys.readouterr().err
    # with the prize on, what it needs is said first
    assert main(["--params", str(PROJECT_PARAMS), "train", "-S", "model.gnn.pooling=max", *argv[3:]]) == 2
    assert "it needs model.gnn.pooling='question', got 'max'" in capsys.readouterr().err
    assert main(["--params", str(PROJECT_PARAMS), "train", "-S", "runtime.deterministic=always", *argv[3:]]) == 2
    assert "runtime.deterministic must be true, false or warn, got 'always'" in capsys.readouterr().err
    assert main(["--params", str(PROJECT_PARAMS), "train", "-S", "grounding.copy_weight=1.0", *argv[3:]]) == 2
    assert "grounding.copy_weight must be within [0, 1), got 1.0" in capsys.readouterr().err


def test_params_yaml_is_the_one_source_of_defaults(tmp_path, capsys):
    params = tmp_path / "params.yaml"
    params.write_text("model:\n  variant: dygenc\n")
    assert main(["--params", str(params), "inspect", str(tmp_path)]) == 2
    assert "missing parameter sample, prepare, embed, align, train, runtime" in capsys.readouterr().err
    assert main(["--params", str(PROJECT_PARAMS), "inspect", "-S", "train.epoch=3", str(tmp_path)]) == 2
    assert "unknown parameter train.epoch; valid keys here: batch_size" in capsys.readouterr().err
    assert main(["--params", str(tmp_path / "nope.yaml"), "inspect", str(tmp_path)]) == 2
    assert "nope.yaml not found" in capsys.readouterr().err


def test_the_paper_profile_overlays_params_yaml():
    from dygenc.ablation import PROFILES
    from dygenc.params import load_params

    paper = load_params(PROJECT_PARAMS, overlays=[PROFILES / "paper.yaml"])
    assert (paper.align.enabled, paper.model.projector, paper.model.gnn.pooling) == (False, "mlp", "mean")
    assert (paper.train.lr, paper.train.epochs, paper.train.patience, paper.model.graph_dim) == (2e-5, 5, 2, 384)
    assert paper.train.epochs > paper.train.patience  # early stopping can fire


def test_a_split_fed_by_two_datasets_takes_their_episodes_in_turn(pipeline):
    """train mixes the STAR-format sample, data/agqa and data/episodes from its first episodes on,
    not one after the other (an epoch that reads a share of the split sees all three)."""
    from dygenc.data.shards import iter_episodes

    def kind(question) -> str:
        if not question.categories:
            return "star"
        return "episodes" if question.question_id.startswith("episodes_") else "agqa"

    first = [e for e, _ in itertools.islice(iter_episodes(pipeline / "shards" / "train"), 6)]
    # one after the other would start with all of STAR's 8 episodes
    assert {kind(e.questions[0]) for e in first} == {"star", "agqa", "episodes"}
    index = json.loads((pipeline / "shards" / "train" / "index.json").read_text())
    assert index["dataset"] == "star+agqa+episodes"


def test_a_further_dataset_needs_its_folder(pipeline, tmp_path, capsys):
    extra = "prepare.also={robot: {dataset: episodes, splits: {test_robot: test}}}"
    argv = ["prepare", "-S", extra, "--raw", str(pipeline / "data"), "--out", str(tmp_path / "shards")]
    assert main(argv) == 2
    assert f"prepare.also.robot: no folder {pipeline / 'data' / 'robot'}" in capsys.readouterr().err
    assert not (tmp_path / "shards").exists()
