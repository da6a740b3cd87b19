"""Scenes whose actions are written as people and perception models write them: the trained model
on the sample's robot-format episodes with every action on their edges in another inflection,
answered through the one answering path with ``translation.inflected_actions`` on and off.

The sample's episodes, like the training edges, carry an action in its base form (*open*, *put
down*, joined with a contact relation: *touching, open*); a hand-written scene or a captioning model
often writes *opening*, *opens* or *opened*. Views of the same episodes, each action part of an edge
label (the model's training relations stay as they are) rewritten:

- ``as written``: the file's episodes (with the switch on, ``test_episodes`` in ``metrics/eval.json``);
- ``gerund``, ``third person``, ``past``: *opening*, *opens*, *opened* (*putting down*, its particle kept).

The switch reads such a label as the action in its base form again, unless it is a training
relation: a gerund that is one (*sitting on*, *drinking from*, *lying on*: the contact relation of
*sit on*, *drink from*, *lie on*) stays a relation. Every question keeps its answer; the questions
about actions alone (AGQA's families without a relation) are scored too. Prints a table and writes
it as JSON to ``--out``. Run from the repository root after ``make demo``:

    .venv/bin/python benchmarks/scene_wordings.py [--model artifacts/model] [--episodes data/episodes/test.jsonl ...]
"""

from __future__ import annotations

import argparse
import dataclasses

from lemminflect import getInflection
from sparse_scenes import answered, episodes_of, scores

from dygenc.answering import Answerer, AnswerSettings
from dygenc.data.graphs import EDGE_LABEL_SEPARATOR, names_action
from dygenc.io import write_json
from dygenc.params import load_params
from dygenc.sample.episodes import about_relations

VIEWS = {"as written": None, "gerund": "VBG", "third person": "VBZ", "past": "VBD"}  # -> lemminflect's tag


def inflected(label: str, tag: str, relations: frozenset[str]) -> str:
    """An edge label with each of its action parts' verb in the inflection ``tag``."""
    parts = []
    for part in label.split(EDGE_LABEL_SEPARATOR):
        if names_action(part, relations):
            verb, *particle = part.split()
            part = " ".join([getInflection(verb, tag)[0], *particle])
        parts.append(part)
    return EDGE_LABEL_SEPARATOR.join(parts)


def rewritten(episode: dict, tag: str, relations: frozenset[str]) -> dict:
    frames = [
        {**f, "edges": [{**e, "label": inflected(e["label"], tag, relations)} for e in f["edges"]]}
        for f in episode["frames"]
    ]
    return {**episode, "frames": frames}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="artifacts/model")
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--episodes", nargs="+", default=["data/episodes/test.jsonl"])
    parser.add_argument("--out", default="benchmarks/results/scene_wordings.json")
    args = parser.parse_args()
    params = load_params(args.params)
    settings = AnswerSettings.from_params(params)
    answerers = {
        switch: Answerer(
            args.model,
            dataclasses.replace(
                settings, translation=dataclasses.replace(settings.translation, inflected_actions=switch)
            ),
        )
        for switch in (True, False)
    }
    relations = answerers[True].translator.relations  # the model's training relations, as translation reads them
    result: dict[str, dict] = {}
    for path in args.episodes:
        episodes = episodes_of(path)
        result[path] = {}
        for view, tag in VIEWS.items():
            shown = [rewritten(e, tag, relations) for e in episodes] if tag else episodes
            result[path][view] = {}
            for switch, answerer in answerers.items():
                records = answered(answerer, params, shown, path)
                row = {
                    "all": scores(records),
                    "actions": scores([r for r in records if not about_relations(r.get("categories") or {})]),
                }
                result[path][view]["on" if switch else "off"] = row
                print(
                    f"{path}  {view:<13} inflected_actions {'on ' if switch else 'off'}  every question "
                    f"{row['all']['accuracy']:.3f}  actions {row['actions']['accuracy']:.3f} "
                    f"(binary {row['actions']['binary']:.3f}, open {row['actions']['open']:.3f}, "
                    f"{row['actions']['n']} questions)",
                    flush=True,
                )
    write_json(args.out, {"model": args.model, "episodes": args.episodes, "views": result})
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
