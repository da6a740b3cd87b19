"""``dygenc sample DIR``: the embedded sample (``make sample`` runs it): STAR-format questions in
``DIR``, AGQA-format questions over the same world in ``DIR/agqa`` and AGQA's question families over
episodes in the robot's format in ``DIR/episodes`` (the new rooms of ``test_novel_rooms`` asked in
both: STAR's forms in ``DIR``, AGQA's families in ``DIR/episodes``); or data in AGQA 2.0's layout
alone, at any size and AGQA's density of questions per video (``--format agqa``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from dygenc.params import Params, SampleParams


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", type=Path)
    parser.add_argument(
        "--format",
        choices=("star", "agqa"),
        default="star",
        help="star: STAR_{train,val,test,test_novel_objects,test_novel_verbs,val_novel_objects,val_novel_verbs,test_novel_rooms}.json (the embedded sample); agqa: AGQA 2.0's layout (train, test), any size",
    )
    parser.add_argument("--train-questions", type=int, help="default: sample.train_questions")
    parser.add_argument("--val-questions", type=int, help="STAR format only (default: sample.val_questions)")
    parser.add_argument("--test-questions", type=int, help="default: sample.test_questions")


def split_sizes(cfg: SampleParams, fmt: str) -> dict[str, int]:
    """Questions per split: STAR's format has train / val / test and the open-vocabulary splits (the
    relabelled ones and the new rooms); AGQA's train / test (its val is carved out of train by
    ``prepare``)."""
    if fmt == "agqa":
        return {"train": cfg.train_questions, "test": cfg.test_questions}
    from dygenc.sample import rooms
    from dygenc.sample.star import NOVEL_SPLITS

    sizes = {"train": cfg.train_questions, "val": cfg.val_questions, "test": cfg.test_questions}
    novel = [*NOVEL_SPLITS, rooms.SPLIT]
    return sizes | {split: cfg.novel_questions for split in novel if cfg.novel_questions}


def report(written: dict[str, int], where: Path) -> None:
    print(f"sample: wrote {', '.join(f'{n} {split} questions' for split, n in written.items())} to {where}")


def main(args: argparse.Namespace, params: Params) -> None:
    from dygenc.errors import ParamsError
    from dygenc.sample.agqa import check_boost

    cfg = params.sample
    check_boost(cfg.train_template_boost)
    boosts = {"train": cfg.train_template_boost}  # the test splits keep their templates' mix
    sizes = split_sizes(cfg, args.format)
    for split, value in (("train", args.train_questions), ("val", args.val_questions), ("test", args.test_questions)):
        if value is not None:
            if split not in sizes:
                raise ParamsError(
                    f"--{split}-questions: the {args.format} format has no {split} split ({', '.join(sizes)})"
                )
            sizes[split] = value
    if args.format == "agqa":
        from dygenc.sample.agqa import write_agqa_sample

        written = write_agqa_sample(args.dir, cfg.seed, sizes, boosts=boosts)
    else:
        from dygenc.sample import rooms
        from dygenc.sample.agqa import write_agqa_sample
        from dygenc.sample.star import write_sample

        taken: set[str] = set()  # video ids: none in two datasets
        worlds = {rooms.SPLIT: rooms.NOVEL_ROOMS}
        written = write_sample(args.dir, cfg.seed, sizes, cfg.questions_per_type, taken, worlds)
        agqa = {"train": cfg.agqa_train_questions, "test": cfg.agqa_test_questions}
        if any(agqa.values()):
            mixed = write_agqa_sample(
                args.dir / "agqa",
                cfg.seed,
                agqa,
                cfg.agqa_questions_per_video,
                taken,
                reworded=True,
                novel_phrasing=True,
                boosts=boosts,
            )
            report(mixed, args.dir / "agqa")
        episodes = {"train": cfg.episode_train_questions, "test": cfg.episode_test_questions}
        if rooms.SPLIT in sizes:  # the new rooms asked in AGQA's families too
            episodes[rooms.SPLIT] = sizes[rooms.SPLIT]
        if any(episodes.values()):
            from dygenc.sample.episodes import write_episode_sample

            out = args.dir / "episodes"
            shares = cfg.episode_short_share, cfg.episode_perceived_share
            per_video = cfg.agqa_questions_per_video
            written_episodes = write_episode_sample(
                out, cfg.seed, episodes, per_video, taken, *shares, worlds, boosts, cfg.episode_sparse_share
            )
            report(written_episodes, out)
    report(written, args.dir)
