import json
import random
import re
from collections import Counter
from pathlib import Path

import pytest

from dygenc.cli import main
from dygenc.data.agqa import load_restricted_pickle
from dygenc.data.graphs import normalize_answer
from dygenc.data.shards import iter_episodes
from dygenc.sample.agqa import (
    AG_CONTACT,
    NOVEL_PHRASING,
    REL_FORMS,
    VideoQuestions,
    article,
    make_video,
    split_videos,
    write_agqa_sample,
)
from dygenc.sample.phrasing import held_out_forms, reword, trained_forms
from dygenc.sample.star import NOVEL_OBJECTS, NOVEL_VERB_FORMS, OBJECT_SYNONYMS, VERB_SYNONYMS
from dygenc.sample.world import GERUND, HOUSEHOLD, PLURAL, VERB_FORMS

PROJECT = Path(__file__).resolve().parents[1]
FIELDS = [
    "question",
    "answer",
    "video_id",
    "global",
    "local",
    "ans_type",
    "steps",
    "semantic",
    "structural",
    "novel_comp",
    "more_steps",
    "sg_grounding",
    "program",
]
REASONING = {
    "obj-rel",
    "rel-act",
    "obj-act",
    "superlative",
    "sequencing",
    "exists",
    "duration-comparison",
    "action-recognition",
}


@pytest.fixture(scope="module")
def agqa_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("agqa-sample") / "raw"
    assert (
        main(
            [
                "sample",
                str(out),
                "--format",
                "agqa",
                "-S",
                "sample.seed=3",
                "--train-questions",
                "2500",
                "--test-questions",
                "900",
            ]
        )
        == 0
    )
    return out


def questions(root: Path, split: str) -> dict:
    return json.loads((root / "AGQA_balanced" / f"{split}_balanced.txt").read_text())


def test_the_article_follows_the_printed_name():
    assert article("extension cord", "extension cord") == "an"
    assert article("cup/glass/bottle", "cup") == "a"
    assert article("clothes", "clothes") == "some"
    assert article("extension cord", "red extension cord") == "a"  # a perceived name's own first word


def test_sizes_follow_agqa_2(agqa_dir):
    assert (split_videos("train", 1_600_872), split_videos("test", 669_195)) == (7_787, 1_814)
    for split, n in (("train", 2500), ("test", 900)):
        records = questions(agqa_dir, split)
        assert len(records) == n
        assert len({r["video_id"] for r in records.values()}) == split_videos(split, n)
    graphs = load_restricted_pickle(agqa_dir / "AGQA_scene_graphs" / "AGQA_train_stsgs.pkl")
    assert set(graphs) == {r["video_id"] for r in questions(agqa_dir, "train").values()}
    with pytest.raises(ValueError, match="AGQA has the splits train, test, not 'val'"):
        write_agqa_sample(agqa_dir.parent / "x", 0, {"val": 10})


def test_question_records_have_agqa_fields_and_categories(agqa_dir):
    train, test = questions(agqa_dir, "train"), questions(agqa_dir, "test")
    for record in [*train.values(), *test.values()]:
        assert list(record) == FIELDS
        assert set(record["global"]) <= REASONING
        assert record["semantic"] in {"object", "relation", "action"}
        assert record["structural"] in {"query", "compare", "choose", "logic", "verify"}
        assert record["ans_type"] == ("binary" if record["answer"] in ("Yes", "No", "Before", "After") else "open")
        assert isinstance(record["steps"], int) and record["novel_comp"] in (0, 1) and record["more_steps"] == 0
        for span, ids in record["sg_grounding"].items():
            assert span == "X-X" or record["question"][slice(*map(int, span.split("-")))]
            assert all(isinstance(i, str) for i in ids)
    assert Counter(g for r in train.values() for g in r["global"]).keys() == REASONING
    assert {r["structural"] for r in train.values()} == {"query", "compare", "choose", "logic", "verify"}
    answers = Counter(r["answer"] for r in train.values() if r["ans_type"] == "binary")
    assert abs(answers["Yes"] - answers["No"]) <= 0.05 * sum(answers.values())
    assert 0.35 < sum(answers.values()) / len(train) < 0.65
    # held-out compositions: asked in the test split only
    assert not any(r["novel_comp"] for r in train.values()) and any(r["novel_comp"] for r in test.values())
    order = [r["video_id"] for r in train.values()]
    assert order != sorted(order, key=order.index)  # a video's questions are not contiguous


def contains_vertex(entries, vertex):
    """Whether a list of linked entries holds this very vertex (``in`` would compare linked dicts)."""
    return any(entry is vertex for entry in entries)


def test_scene_graphs_have_agqa_vertices_linked_frame_to_frame(agqa_dir):
    graphs = load_restricted_pickle(agqa_dir / "AGQA_scene_graphs" / "AGQA_test_stsgs.pkl")
    eng = json.loads((agqa_dir / "ENG.txt").read_text())
    kinds = Counter()
    for video_id, graph in graphs.items():
        frames = sorted((v for v in graph.values() if v["type"] == "frame"), key=lambda v: v["id"])
        assert frames[0]["prev"] is None and frames[-1]["next"] is None
        assert all(a["next"] is b and b["prev"] is a for a, b in zip(frames, frames[1:]))
        for vertex_id, vertex in graph.items():
            kinds[vertex["type"]] += 1
            assert vertex["id"] == vertex_id
            if vertex["type"] == "object":
                assert re.fullmatch(r"o\d+/\d{6}", vertex_id) and vertex["class"] in eng
                assert (
                    vertex["bbox"] is None
                    if not vertex["visible"]
                    else (
                        type(vertex["bbox"]) is tuple
                        and len(vertex["bbox"]) == 4
                        and all(isinstance(x, float) for x in vertex["bbox"])
                    )
                )
                tag = f"{video_id}.mp4/{eng[vertex['class']]}/{vertex['frame_num']}"
                assert vertex["metadata"] == {"tag": tag, "set": "test"}
                for link, back in (("next", "prev"), ("prev", "next")):
                    other = vertex[link]
                    assert other is None or (other["class"] == vertex["class"] and other[back] is vertex)
                assert all(
                    contains_vertex(r["objects"], vertex)
                    for kind in ("attention", "spatial", "contact")
                    for r in vertex[kind]
                )
            elif vertex["type"] == "action":
                assert re.fullmatch(r"c\d{3}/\d+", vertex_id) and vertex["charades"] == vertex_id.split("/")[0]
                assert vertex["end"] > vertex["start"]
                assert vertex["length"] == pytest.approx(vertex["end"] - vertex["start"], abs=1e-3)
                assert vertex["all_f"] and all(contains_vertex(graph[f]["actions"], vertex) for f in vertex["all_f"])
                assert vertex["phrase"] == eng[vertex["charades"]]
            elif vertex["type"] != "frame":
                assert vertex["type"] in ("attention", "spatial", "contact", "verb")
                assert re.fullmatch(r"[rv]\d+/\d{6}", vertex_id) and vertex["class"] in eng
                assert contains_vertex(graph[vertex["frame"]][vertex["type"]], vertex) and vertex["objects"]
        for frame in frames:
            assert frame["objects"]["names"] == [o["class"] for o in frame["objects"]["vertices"]]
            assert all(o["attention"] and o["spatial"] and o["contact"] for o in frame["objects"]["vertices"])
    assert set(kinds) == {"frame", "object", "attention", "spatial", "contact", "verb", "action"}


def test_generator_is_deterministic(tmp_path):
    for name in ("a", "b"):
        write_agqa_sample(tmp_path / name, seed=1, split_sizes={"train": 300, "test": 200})
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 5
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_cli_keeps_each_formats_held_out_split(tmp_path, capsys):
    assert main(["sample", str(tmp_path / "a"), "--format", "agqa", "--val-questions", "5"]) == 2
    assert "--val-questions: the agqa format has no val split (train, test)" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    # STAR's format has all three splits, and the open-vocabulary splits beside them
    argv = ["sample", str(tmp_path / "b"), "--train-questions", "8", "--val-questions", "4", "--test-questions", "4"]
    assert main([*argv, "-S", "sample.novel_questions=4"]) == 0
    assert sorted(p.name for p in (tmp_path / "b").glob("STAR_*.json")) == [
        "STAR_test.json",
        "STAR_test_novel_objects.json",
        "STAR_test_novel_rooms.json",
        "STAR_test_novel_verbs.json",
        "STAR_train.json",
        "STAR_val.json",
        "STAR_val_novel_objects.json",
        "STAR_val_novel_verbs.json",
    ]


# --- the answer of every question, read off the prepared episode's graphs -----------------------

CONTACTS = {r.replace("_", " ") for r in AG_CONTACT} - {"not contacting", "other relationship"}
PARTICIPLES = {participle for _, participle in REL_FORMS.values()}
BASES = {base: participle for base, participle in REL_FORMS.values()}
VERB_OF_GERUND = {gerund: verb for verb, gerund in GERUND.items()}
VERB_OF_BASE = {forms[0]: verb for verb, forms in VERB_FORMS.items()}


def _alternatives(words) -> str:
    return "|".join(re.escape(w) for w in sorted(words, key=len, reverse=True))


VERB_OF_IT = {HOUSEHOLD.it_phrase(verb): verb for verb in VERB_FORMS}
R, P, V = _alternatives(BASES), _alternatives(PARTICIPLES), _alternatives(VERB_OF_BASE)
IT = _alternatives(VERB_OF_IT)
A = rf"(?:{_alternatives(VERB_OF_GERUND)}) the \w+"


class Seen:
    """What a question's frames show: per frame (time order) its (object, label) edges from the person."""

    def __init__(self, episode, question):
        self.frames = []
        for frame in episode.question_frames(question):
            g = frame.graph
            edges = {
                (g.nodes[t], label)
                for s, t, labels in g.edges
                if g.nodes[s] == "person"
                for label in labels.split(", ")
            }
            self.frames.append((frame.t, edges))

    def holds(self, obj, participle, frames=None):
        labels = CONTACTS if participle == "contacting" else {participle}
        return any((obj, label) in edges for _, edges in (frames or self.frames) for label in labels)

    def objects(self, participle, frames=None):
        return {o for o in {o for _, e in self.frames for o, _ in e} if self.holds(o, participle, frames)}

    def acting(self, action):  # frames where the person does "opening the door"
        gerund, obj = action.rsplit(" the ", 1)
        return [f for f in self.frames if (obj, VERB_OF_GERUND[gerund]) in f[1]]

    def side(self, when, action):
        times = [t for t, _ in self.acting(action)]
        return [f for f in self.frames if (f[0] < min(times) if when == "before" else f[0] > max(times))]

    def first(self, obj, participle, last=False):
        times = [t for t, e in self.frames if self.holds(obj, participle, [(t, e)])]
        return max(times) if last else min(times)

    def verbed(self, verb, frames=None):
        return {o for _, e in (frames or self.frames) for o, label in e if label == verb}

    def actions(self, frames=None):  # (start time, verb, object) of each action, in time order
        runs, previous = [], set()
        for t, edges in frames or self.frames:
            current = {(label, obj) for obj, label in edges if label in GERUND}
            runs += sorted((t, verb, obj) for verb, obj in current - previous)
            previous = current
        return runs

    def done(self, verb, obj):  # times of the frames where the person does verb to obj
        return [t for t, e in self.frames if (obj, verb) in e]

    def length(self, action):
        times = [t for t, _ in self.acting(action)]
        return min(t for t, _ in self.frames if t > max(times)) - min(times)


def phrase(verb, obj):
    return f"{GERUND[verb]} {'some' if obj in PLURAL else 'a'} {obj}"


def one(objects):
    (obj,) = objects
    return obj


def yes(value):
    return "Yes" if value else "No"


ORACLE = [
    (rf"Did they (?P<r>{R}) (?:a|some) (?P<o>\w+)", lambda s, m: yes(s.holds(m["o"], BASES[m["r"]]))),
    (
        rf"Did they (?P<r>{R}) (?:a|some) (?P<o>\w+) (?P<w>before|after) (?P<a>{A})",
        lambda s, m: yes(s.holds(m["o"], BASES[m["r"]], s.side(m["w"], m["a"]))),
    ),
    (
        rf"Did they (?P<r>{R}) both (?:a|some) (?P<x>\w+) and (?:a|some) (?P<y>\w+)",
        lambda s, m: yes(s.holds(m["x"], BASES[m["r"]]) and s.holds(m["y"], BASES[m["r"]])),
    ),
    (
        rf"Did they (?P<r>{R}) (?:a|some) (?P<x>\w+) or (?:a|some) (?P<y>\w+) but not both",
        lambda s, m: yes(s.holds(m["x"], BASES[m["r"]]) != s.holds(m["y"], BASES[m["r"]])),
    ),
    (rf"What were they (?P<p>{P})", lambda s, m: one(s.objects(m["p"]))),
    (
        rf"What were they (?P<p>{P}) (?P<w>before|after) (?P<a>{A})",
        lambda s, m: one(s.objects(m["p"], s.side(m["w"], m["a"]))),
    ),
    (
        rf"Were they (?P<p>{P}) the (?P<x>\w+) or the (?P<y>\w+)",
        lambda s, m: one({o for o in (m["x"], m["y"]) if s.holds(o, m["p"])}),
    ),
    (
        rf"Which were they (?P<p>{P}) first, the (?P<x>\w+) or the (?P<y>\w+)",
        lambda s, m: min((m["x"], m["y"]), key=lambda o: s.first(o, m["p"])),
    ),
    (
        rf"Was the (?P<o>\w+) the first thing they were (?P<p>{P})",
        lambda s, m: yes(s.first(m["o"], m["p"]) < min(s.first(o, m["p"]) for o in s.objects(m["p"]) - {m["o"]})),
    ),
    (
        rf"What was the (?P<w>first|last) thing they were (?P<p>{P})",
        lambda s, m: (max if m["w"] == "last" else min)(
            s.objects(m["p"]), key=lambda o: s.first(o, m["p"], m["w"] == "last")
        ),
    ),
    (rf"What did they (?P<v>{V})", lambda s, m: one(s.verbed(VERB_OF_BASE[m["v"]]))),
    (rf"Did they (?P<v>{V}) the (?P<o>\w+)", lambda s, m: yes(m["o"] in s.verbed(VERB_OF_BASE[m["v"]]))),
    (
        rf"Did they (?P<v>{V}) the (?P<o>\w+) (?P<w>before|after) (?P<a>{A})",
        lambda s, m: yes(m["o"] in s.verbed(VERB_OF_BASE[m["v"]], s.side(m["w"], m["a"]))),
    ),
    (
        rf"Did they (?P<v>{V}) the (?P<x>\w+) or the (?P<y>\w+)",
        lambda s, m: one({m["x"], m["y"]} & s.verbed(VERB_OF_BASE[m["v"]])),
    ),
    (
        rf"What did they (?P<v>{V}) (?P<w>before|after) (?P<a>{A})",
        lambda s, m: one(s.verbed(VERB_OF_BASE[m["v"]], s.side(m["w"], m["a"]))),
    ),
    (
        rf"What did they do (?:right|just) (?P<w>before|after) (?P<a>{A})",
        lambda s, m: phrase(*s.actions(s.side(m["w"], m["a"]))[0 if m["w"] == "after" else -1][1:]),
    ),
    (r"What did they do (?P<w>first|last)", lambda s, m: phrase(*s.actions()[0 if m["w"] == "first" else -1][1:])),
    (
        rf"Were they (?P<x>{A}) or (?P<y>{A}) for longer",
        lambda s, m: (lambda a: phrase(VERB_OF_GERUND[a.rsplit(" the ", 1)[0]], a.rsplit(" the ", 1)[1]))(
            max((m["x"], m["y"]), key=s.length)
        ),
    ),
    (
        rf"Were they (?P<x>{A}) for longer than they were (?P<y>{A})",
        lambda s, m: yes(s.length(m["x"]) > s.length(m["y"])),
    ),
    (
        rf"What were they doing to the (?P<o>\w+) (?P<w>before|after) (?P<a>{A})",
        lambda s, m: one({p for p in PARTICIPLES & CONTACTS if s.holds(m["o"], p, s.side(m["w"], m["a"]))}),
    ),
    (
        rf"Were they (?P<p>{P}) the (?P<o>\w+) while (?P<a>{A})",
        lambda s, m: yes(s.holds(m["o"], m["p"], s.acting(m["a"]))),
    ),
    (
        rf"Did they (?P<v>{V}) the (?P<o>\w+) before or after (?P<a>{A})",
        lambda s, m: (
            "Before" if max(s.done(VERB_OF_BASE[m["v"]], m["o"])) < min(t for t, _ in s.acting(m["a"])) else "After"
        ),
    ),
    (
        rf"Were they (?P<a>{A}) (?P<w>first|last)",
        lambda s, m: yes(
            s.actions()[0 if m["w"] == "first" else -1][1:]
            == (VERB_OF_GERUND[m["a"].rsplit(" the ", 1)[0]], m["a"].rsplit(" the ", 1)[1])
        ),
    ),
    (
        rf"Did they (?P<v>{V}) the (?P<o>\w+) or (?P<u>{IT})",
        lambda s, m: (
            f"{VERB_FORMS[one({VERB_OF_BASE[m['v']], VERB_OF_IT[m['u']]} & {v for _, v, o in s.actions() if o == m['o']})][1]} the {m['o']}"
        ),
    ),
]
ORACLE = [(re.compile(pattern + r"\?"), answer) for pattern, answer in ORACLE]


def oracle(episode, question) -> str:
    matches = [(p, answer) for p, answer in ORACLE if p.fullmatch(question.question)]
    assert len(matches) == 1, question.question
    pattern, answer = matches[0]
    return answer(Seen(episode, question), pattern.fullmatch(question.question))


def test_action_questions_deny_other_actions_on_objects_in_view():
    """*Did they close the door?* is asked of objects the video shows, never in a relation's words
    (*hold*, *sit on*: obj_exists asks those); a *no* is often another verb on an object the person
    acted on (they opened the door)."""
    rng = random.Random(0)
    answers, other_verb = Counter(), 0
    for i in range(30):
        video = make_video(f"V{i}", rng)
        maker = VideoQuestions(video, "train")
        acted = {span.action.obj for span in video.actions}
        for answer, (verb, obj) in maker.candidates("act_exists"):
            question = maker.render("act_exists", (verb, obj)).question
            assert obj in maker.present and not re.match(rf"Did they (?:{R}) ", question), question
            assert (answer == "Yes") == any(
                span.action.verb == verb and span.action.obj == obj for span in video.actions
            )
            answers[answer] += 1
            other_verb += answer == "No" and obj in acted
    assert answers["Yes"] and other_verb > 0.2 * answers["No"]


def test_timed_action_questions_deny_the_action_on_the_other_side_of_the_named_one():
    """*Did they take the cup after opening the door?* is yes where a run of taking the cup lies
    wholly after the opening; a *no* is that action done before it only, or another verb on an object
    acted on after it; an action with frames on both sides is never asked."""
    rng = random.Random(0)
    answers, other_side = Counter(), 0
    for i in range(30):
        video = make_video(f"V{i}", rng)
        maker = VideoQuestions(video, "train")
        for answer, (verb, obj, span, when) in maker.candidates("act_exists_time"):
            frames = maker._range(span, when)
            runs = [maker.action_frames(s) for s in video.actions if (s.action.verb, s.action.obj) == (verb, obj)]
            inside = [r for r in runs if r.start >= frames.start and r.stop <= frames.stop]
            assert (answer == "Yes") == bool(inside)
            if answer == "No":
                assert not any(set(r) & set(frames) for r in runs)
                other_side += bool(runs)
            question = maker.render("act_exists_time", (verb, obj, span, when)).question
            assert question.endswith(f" {when} {maker.classes.named_action(span.action)}?"), question
            answers[answer] += 1
    assert answers["Yes"] and other_side > 0.2 * answers["No"]


def test_short_videos_are_a_few_actions_one_frame_per_state():
    rng = random.Random(1)
    for i in range(20):
        video = make_video(f"V{i}", rng, short=True)
        assert 2 <= len(video.actions) <= 3 and len(video.frame_ids) <= 13  # 3 x (walk, wait, act twice), then rest


def test_generated_data_prepares_and_every_answer_follows_from_the_graphs(agqa_dir, tmp_path):
    outs = []
    for name in ("a", "b"):
        outs.append(tmp_path / name)
        assert (
            main(
                [
                    "prepare",
                    "-S",
                    "prepare.dataset=agqa",
                    "-S",
                    "prepare.splits={train: train, test: test}",
                    "-S",
                    "prepare.also={}",
                    "--raw",
                    str(agqa_dir),
                    "--out",
                    str(outs[-1]),
                ]
            )
            == 0
        )
    shards = sorted(p.relative_to(outs[0]) for p in outs[0].rglob("*.tar"))
    assert shards and all((outs[0] / p).read_bytes() == (outs[1] / p).read_bytes() for p in shards)
    stats = json.loads((outs[0] / "stats.json").read_text())
    assert stats["test"]["questions"] == 900 and stats["train"]["questions"] > 0.95 * 2500
    checked = Counter()
    for split in ("train", "test"):
        for episode, _ in iter_episodes(outs[0] / split):
            for question in episode.questions:
                assert normalize_answer(oracle(episode, question)) == question.answer, question.question
                checked[question.categories["structural"][0]] += 1
    assert sum(checked.values()) == stats["train"]["questions"] + 900 and len(checked) == 5


_PARTICLE_LAST = re.compile(r"\b(?:pick up|lay down|put down|turn on|switch on) it\b")  # "pick it up", not "pick up it"


def test_questions_reworded_and_in_held_out_wordings_are_the_same_questions(agqa_dir, tmp_path):
    """The mixed sample's AGQA part words each question in trained forms at random; its
    ``novel_phrasing`` split asks the test questions again with held-out forms, which no training
    question uses. Everything but the question text is the same as the templates' own data."""
    sizes = {"train": 2500, "test": 900}
    write_agqa_sample(tmp_path / "worded", 3, sizes, reworded=True, novel_phrasing=True)
    held_out = re.compile(rf"\b(?:{'|'.join(held_out_forms())})\b")
    for split in ("train", "test"):
        plain, worded = questions(agqa_dir, split), questions(tmp_path / "worded", split)
        assert list(plain) == list(worded)
        assert all({**worded[q], "question": plain[q]["question"]} == plain[q] for q in plain)
        assert not any(held_out.search(r["question"]) for r in worded.values()), split
        assert not [r for r in worded.values() if _PARTICLE_LAST.search(r["question"])], split
        changed = sum(worded[q]["question"] != plain[q]["question"] for q in plain) / len(plain)
        assert 0.3 < changed < 0.9, (split, changed)  # the templates' own wording stays one of the forms
    test, novel = questions(agqa_dir, "test"), questions(tmp_path / "worded", NOVEL_PHRASING)
    assert [q.removeprefix(NOVEL_PHRASING) for q in novel] == [q.removeprefix("test") for q in test]
    for qid, record in novel.items():
        twin = test["test" + qid.removeprefix(NOVEL_PHRASING)]
        assert held_out.search(record["question"]) and {**record, "question": twin["question"]} == twin
        assert not _PARTICLE_LAST.search(record["question"])
    graphs = tmp_path / "worded" / "AGQA_scene_graphs"
    assert (graphs / f"AGQA_{NOVEL_PHRASING}_stsgs.pkl").read_bytes() == (graphs / "AGQA_test_stsgs.pkl").read_bytes()


def _wordings(question: str, held_out: bool = False) -> set[str]:
    return {reword(question, random.Random(i), held_out) for i in range(80)}


def test_a_question_about_an_action_is_also_asked_in_the_passive_and_with_its_verbs_joined():
    """The passive agrees with its thing and leaves out verbs of a preposition (*sit on*); its held-out
    form is the *get* passive. Two verbs on one thing share it; the first action is also *the first
    thing they did*. Every wording keeps the question's clause and choices."""
    timed = _wordings("Did they take the cup after opening the door?")
    assert {"Was the cup taken after opening the door?", "Was the cup picked up after they opened the door?"} <= timed
    assert "Were the clothes put down before or after they opened the door?" in _wordings(
        "Did they put down the clothes before or after opening the door?"
    )
    assert "Was the cup or the dish taken?" in _wordings("Did they take the cup or the dish?")
    assert "What was taken after they opened the door?" in _wordings("What did they take after opening the door?")
    assert not any(w.startswith("Was") for w in _wordings("Did they sit on the chair?"))
    assert not any(w.startswith("Was") for w in _wordings("Did they hold a cup after opening the door?"))
    assert _wordings("Did they eat the sandwich?", held_out=True) == {"Did the sandwich get eaten?"}
    assert "Did they open or close the laptop?" in _wordings("Did they open the laptop or close it?")
    assert "Did they put down or take the cup?" in _wordings("Did they put down the cup or take it?")
    assert "What was the first thing the person did?" in _wordings("What did they do first?")
    assert "Was opening the door the last thing they did?" in _wordings("Were they opening the door last?")
    assert "What was the last thing someone did?" in _wordings("What did they do last?", held_out=True)


def test_no_trained_wording_uses_an_open_vocabulary_word():
    """A wording that training questions use must not teach a word the open-vocabulary splits hold out."""
    held = set(NOVEL_OBJECTS) | set(NOVEL_VERB_FORMS) | {w for ws in OBJECT_SYNONYMS.values() for w in ws}
    held |= {w for ws in VERB_SYNONYMS.values() for w in ws}
    pattern = re.compile(rf"\b(?:{_alternatives(held)})\b")
    assert not [form for form in trained_forms() if pattern.search(form)]


def test_a_boost_raises_a_templates_share_of_training_questions_alone(agqa_dir, tmp_path, capsys):
    """A boost multiplies a template's share of the train split (where the videos allow);
    the test split, its scene graphs and the train split's videos are what they are without it."""
    sizes = {"train": 2500, "test": 900}
    boost = {"act_longer_choose": 3.0, "act_longer_verify": 3.0}
    write_agqa_sample(tmp_path / "boosted", 3, sizes, boosts={"train": boost})

    def durations(root: Path, split: str) -> int:
        return sum("duration-comparison" in r["global"] for r in questions(root, split).values())

    plain, boosted = durations(agqa_dir, "train"), durations(tmp_path / "boosted", "train")
    assert boosted > 1.5 * plain > 0, (plain, boosted)
    assert questions(tmp_path / "boosted", "test") == questions(agqa_dir, "test")
    graphs = "AGQA_scene_graphs/AGQA_test_stsgs.pkl"
    assert (tmp_path / "boosted" / graphs).read_bytes() == (agqa_dir / graphs).read_bytes()
    videos = {r["video_id"] for r in questions(agqa_dir, "train").values()}
    assert {r["video_id"] for r in questions(tmp_path / "boosted", "train").values()} == videos
    argv = ["sample", str(tmp_path / "refused"), "-S", "sample.train_template_boost={act_longest: 2}"]
    assert main(argv) == 2
    assert "sample.train_template_boost: no AGQA template 'act_longest'" in capsys.readouterr().err
    assert not (tmp_path / "refused").exists()
    assert main(["sample", str(tmp_path / "refused"), "-S", "sample.train_template_boost={act_exists: 0}"]) == 2
    assert "sample.train_template_boost.act_exists must be above 0" in capsys.readouterr().err
