"""The embedded sample: deterministic household episodes of the world in ``world.py``, written in
STAR's exact layout.

A scene is a few *stations* (groups of objects the person can reach from one spot). The person walks
between stations and performs actions (verb-object pairs from STAR's vocabulary) on the objects there;
every frame is a STAR situation: person-object spatial relations at the current station, a contact
relation and the action while it lasts, object-object relations, visible objects. Each graph state
lasts a few frames, so consecutive duplicates are common, as in STAR.

Questions come in STAR's four types and styles, four choices each, and every answer follows from the
graphs:

- Interaction: which object carried a verb edge, or which verb an object received;
- Sequence: the action right before / after a named one;
- Prediction: *routine* episodes perform a short routine, then repeat it and stop one action early;
  the answer is the action the routine says comes next;
- Feasibility: the object the person can reach (is near, at the same station) after a named action
  or at the end, that supports the asked verb.

Answers are drawn uniformly from every candidate that fits a question's text, so a model that only
reads the question is near chance; ``answer_prior_accuracy`` measures exactly that.
"""

from __future__ import annotations

import json
import random
from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from dygenc.data.graphs import normalize_answer, rename_text
from dygenc.io import atomic_dir
from dygenc.sample.world import (
    ACTIONS,
    HOUSEHOLD,
    OBJECTS,
    RELATIONSHIPS,
    SUPPORT,
    VERB_FORMS,
    VERBS,
    Action,
    FrameState,
    Scene,
    World,
    make_scene,
    new_video_id,
    simulate,
)

MIN_CANDIDATES = 4  # a question is asked only when its text admits at least this many answers
QUESTION_TYPES = ("Interaction", "Sequence", "Prediction", "Feasibility")

# Held-out words for the open-vocabulary test splits: never used by the training vocabulary above.
# Synonyms of the sample's objects and verbs (as in STAR's rename perturbation sets) and unrelated
# household / workshop / office words; every episode of a novel split renames all objects (or all
# verbs) to distinct ones, synonyms first where one is free.
OBJECT_SYNONYMS = {
    "broom": ("sweeper",),
    "picture": ("painting", "photograph"),
    "closet/cabinet": ("cupboard", "wardrobe"),
    "blanket": ("quilt", "duvet"),
    "window": ("casement",),
    "table": ("desk",),
    "paper/notebook": ("notepad", "jotter"),
    "refrigerator": ("fridge",),
    "pillow": ("cushion",),
    "cup/glass/bottle": ("mug", "tumbler"),
    "shelf": ("ledge",),
    "shoe": ("sneaker", "boot"),
    "medicine": ("pills",),
    "phone/camera": ("smartphone",),
    "box": ("carton", "crate"),
    "sandwich": ("baguette",),
    "book": ("paperback",),
    "bed": ("mattress", "cot"),
    "clothes": ("garments",),
    "mirror": ("looking glass",),
    "sofa/couch": ("settee",),
    "floor": ("carpet",),
    "bag": ("sack", "satchel"),
    "dish": ("plate", "bowl"),
    "laptop": ("computer",),
    "door": ("gate",),
    "towel": ("washcloth",),
    "food": ("snack",),
    "chair": ("stool",),
    "doorknob": ("handle",),
    "doorway": ("archway",),
    "groceries": ("provisions",),
    "hands": ("fingers",),
    "light": ("lamp",),
    "vacuum": ("hoover",),
    "television": ("tv",),
}
NOVEL_OBJECTS = (
    "kettle", "marker", "screwdriver", "whiteboard", "stapler", "wrench", "hammer", "drill", "toolbox",
    "workbench", "ladder", "toaster", "blender", "stove", "oven", "sink", "faucet", "printer", "monitor",
    "keyboard", "scissors", "paintbrush", "bucket", "sponge", "teapot", "drawer", "bookcase", "rug",
    "curtain", "trash can", "heater", "radio", "clock", "vase", "backpack", "suitcase", "umbrella",
    "helmet", "pliers", "mop", "dustpan", "envelope", "folder", "calculator", "projector", "headphones",
    "charger", "remote control", "thermos", "colander",
)  # fmt: skip
# novel verb -> (base, past, participle); the synonyms of the sample's verbs first
VERB_SYNONYMS = {
    "close": ("seal",),
    "drink": ("sip",),
    "eat": ("munch",),
    "grasp": ("clutch",),
    "hold": ("grip",),
    "lie": ("recline",),
    "open": ("unseal",),
    "put": ("set down",),
    "sit": ("perch",),
    "stand": ("step",),
    "take": ("grab", "fetch"),
    "throw": ("toss", "hurl"),
    "tidy": ("arrange",),
    "turn": ("switch on",),
    "walk": ("pass",),
    "wash": ("rinse", "scrub"),
    "watch": ("observe",),
}
NOVEL_VERB_FORMS = {
    "seal": ("seal", "sealed", "sealed"),
    "set down": ("set down", "set down", "set down"),
    "shut": ("shut", "shut", "shut"),
    "cut": ("cut", "cut", "cut"),
    "sip": ("sip from", "sipped from", "sipped from"),
    "munch": ("munch", "munched", "munched"),
    "clutch": ("clutch", "clutched", "clutched"),
    "grip": ("grip", "gripped", "gripped"),
    "recline": ("recline on", "reclined on", "reclined on"),
    "unseal": ("unseal", "unsealed", "unsealed"),
    "place": ("place", "placed", "placed"),
    "perch": ("perch on", "perched on", "perched on"),
    "step": ("step on", "stepped on", "stepped on"),
    "grab": ("grab", "grabbed", "grabbed"),
    "fetch": ("fetch", "fetched", "fetched"),
    "toss": ("toss", "tossed", "tossed"),
    "hurl": ("hurl", "hurled", "hurled"),
    "arrange": ("arrange", "arranged", "arranged"),
    "switch on": ("switch on", "switched on", "switched on"),
    "pass": ("pass through", "passed through", "passed through"),
    "rinse": ("rinse", "rinsed", "rinsed"),
    "scrub": ("scrub", "scrubbed", "scrubbed"),
    "observe": ("observe", "observed", "observed"),
    "polish": ("polish", "polished", "polished"),
    "inspect": ("inspect", "inspected", "inspected"),
    "weigh": ("weigh", "weighed", "weighed"),
    "measure": ("measure", "measured", "measured"),
    "fold": ("fold", "folded", "folded"),
    "shake": ("shake", "shook", "shaken"),
    "bite": ("bite", "bit", "bitten"),
    "hide": ("hide", "hid", "hidden"),
    "blow": ("blow", "blew", "blown"),
    "steal": ("steal", "stole", "stolen"),
    "ride": ("ride", "rode", "ridden"),
    "sniff": ("sniff", "sniffed", "sniffed"),
    "kick": ("kick", "kicked", "kicked"),
    "paint": ("paint", "painted", "painted"),
    "sketch": ("sketch", "sketched", "sketched"),
    "carve": ("carve", "carved", "carved"),
    "lift": ("lift", "lifted", "lifted"),
}
# raw split -> what its episodes rename (the other splits rename nothing); val_novel_objects and
# val_novel_verbs, with the same held-out words, are where settings for unseen objects and verbs are
# chosen (test_* only report)
NOVEL_SPLITS = {
    "test_novel_objects": "objects",
    "test_novel_verbs": "verbs",
    "val_novel_objects": "objects",
    "val_novel_verbs": "verbs",
}


def askable_verbs(world: World) -> tuple[str, ...]:
    """The verbs enough objects support for a question that asks for the object."""
    return tuple(v for v in world.verbs if len(world.verb_objects[v]) >= MIN_CANDIDATES)


@dataclass(frozen=True)
class Renaming:
    """One episode's consistent renaming to held-out words: every sample object (but the person) or
    every sample verb gets a distinct novel word, in the graphs and in every question string."""

    objects: dict[str, str]
    verbs: dict[str, str]

    def object(self, name: str) -> str:
        return self.objects.get(name, name)

    def action(self, action: Action) -> tuple[str, str, str]:
        """(verb label, object label, action-class phrase) of a renamed action."""
        obj = self.object(action.obj)
        if action.verb in self.verbs:
            verb = self.verbs[action.verb]
            return verb, obj, f"{NOVEL_VERB_FORMS[verb][0]} a {obj}"
        return action.verb, obj, action.forms[3].format(obj)

    def text(self, text: str) -> str:
        """``text`` with every object name / verb form replaced (a capital initial stays capital)."""
        words = dict(self.objects)
        for verb, novel in self.verbs.items():
            words.update(zip(VERB_FORMS[verb][:3], NOVEL_VERB_FORMS[novel]))
        return rename_text(text, words)


def _form_pattern(forms: Sequence[str]) -> tuple[bool, bool]:
    """Which verb forms coincide: a verb renames only to one whose forms coincide alike, so that each
    form of the text has one replacement."""
    return forms[0] == forms[1], forms[1] == forms[2]


def draw_renaming(kind: str, rng: random.Random) -> Renaming:
    """A random renaming of all objects (``kind="objects"``) or all verbs (``"verbs"``): a free
    synonym half of the time, else an unrelated held-out word."""

    def draw(names, synonyms, pool, fits) -> dict[str, str]:
        taken: set[str] = set()
        out = {}
        for name in names:
            free = [w for w in synonyms.get(name, ()) if w not in taken and fits(name, w)]
            others = [w for w in pool if w not in taken and fits(name, w)]
            word = rng.choice(free) if free and (rng.random() < 0.5 or not others) else rng.choice(others)
            taken.add(word)
            out[name] = word
        return out

    if kind == "objects":
        return Renaming(draw(OBJECTS[1:], OBJECT_SYNONYMS, NOVEL_OBJECTS, lambda a, b: True), {})
    if kind == "verbs":
        fits = lambda verb, novel: _form_pattern(VERB_FORMS[verb]) == _form_pattern(NOVEL_VERB_FORMS[novel])  # noqa: E731
        return Renaming({}, draw(VERBS, VERB_SYNONYMS, tuple(NOVEL_VERB_FORMS), fits))
    raise ValueError(f"unknown renaming {kind!r}; choose objects or verbs")


NO_RENAMING = Renaming({}, {})


class StarWriter:
    """Turns frame states into STAR situation records with the sample's class ids (held-out words of
    the novel splits get further ids as they are first used)."""

    def __init__(self) -> None:
        self.object_id = {o: f"o{i:03d}" for i, o in enumerate(OBJECTS)}
        self.relation_id = {r: f"r{i:03d}" for i, r in enumerate(RELATIONSHIPS)}
        self.verb_id = {v: f"v{i:03d}" for i, v in enumerate(VERBS)}
        self.action_id: dict[tuple[str, str], str] = {}  # (verb label, object label) -> action id
        self.action_phrase: dict[str, str] = {}
        for a in ACTIONS:
            self._action(*NO_RENAMING.action(a))

    @staticmethod
    def _id(table: dict[str, str], prefix: str, name: str) -> str:
        return table.setdefault(name, f"{prefix}{len(table):03d}")

    def _action(self, verb: str, obj: str, phrase: str) -> str:
        self._id(self.verb_id, "v", verb)
        self._id(self.object_id, "o", obj)
        if (verb, obj) not in self.action_id:
            self.action_id[verb, obj] = f"a{len(self.action_id):03d}"
            self.action_phrase[self.action_id[verb, obj]] = phrase
        return self.action_id[verb, obj]

    def mapping_files(self) -> dict[str, str]:
        return {
            "object_classes.txt": "".join(f"{i} {o}\n" for o, i in self.object_id.items()),
            "relationship_classes.txt": "".join(f"{i} {r}\n" for r, i in self.relation_id.items()),
            "verb_classes.txt": "".join(f"{i} {v}\n" for v, i in self.verb_id.items()),
            "action_classes.txt": "".join(f"{i} {self.action_phrase[i]}\n" for i in self.action_id.values()),
            "action_mapping.txt": "".join(
                f"{i} {self.verb_id[v]} {self.object_id[o]}\n" for (v, o), i in self.action_id.items()
            ),
        }

    def situation(
        self,
        scene: Scene,
        state: FrameState,
        support: dict[str, str],
        rng: random.Random,
        rename: Renaming = NO_RENAMING,
        world: World = HOUSEHOLD,
    ) -> dict:
        def oid(obj: str) -> str:
            return self._id(self.object_id, "o", rename.object(obj))

        person = oid("person")
        pairs, labels, visible = [], [], []
        here = scene.stations[state.station] if state.station is not None else []
        for obj in scene.objects:
            if obj in here or rng.random() < 0.25:
                visible.append(obj)
        if state.station is None:
            pairs.append([person, oid("floor")])
            labels.append(self.relation_id["standing_on"])
            visible.append("floor")
        for obj in here:
            pairs.append([person, oid(obj)])
            labels.append(self.relation_id[state.spatial[obj]])
        if state.action is not None:
            pairs.append([person, oid(state.action.obj)])
            labels.append(self._id(self.relation_id, "r", world.contact[state.action.verb]))
        for item, (relation, base) in support.items():
            if item in visible and base in visible:
                pairs.append([oid(item), oid(base)])
                labels.append(self.relation_id[relation])
        visible = list(dict.fromkeys(visible))
        return {
            "rel_pairs": pairs,
            "rel_labels": labels,
            "actions": [self._action(*rename.action(state.action))] if state.action is not None else [],
            "bbox": [
                [
                    round(rng.uniform(0, 400), 1),
                    round(rng.uniform(0, 300), 1),
                    round(rng.uniform(400, 640), 1),
                    round(rng.uniform(300, 480), 1),
                ]
                for _ in visible
            ],
            "bbox_labels": [oid(o) for o in visible],
        }


def _choices(answer: str, pool: list[str], fallback: tuple[str, ...], rng: random.Random) -> list[str] | None:
    """The answer and three distractors, preferring ``pool`` (things in the episode)."""
    distractors = [p for p in dict.fromkeys(pool) if p != answer]
    rng.shuffle(distractors)
    rest = [f for f in fallback if f != answer and f not in distractors]
    rng.shuffle(rest)
    picked = (distractors + rest)[:3]
    if len(picked) < 3:
        return None
    options = picked + [answer]
    rng.shuffle(options)
    return options


def _object(name: str) -> str:
    return f"The {name}."


def _phrase(action: Action, form: int) -> str:
    text = action.phrase(form)
    return text[0].upper() + text[1:] + "."


def make_questions(scene: Scene, states: list[FrameState], rng: random.Random, world: World = HOUSEHOLD):
    """Every answerable question of the episode, by type: (template, question, answer, choices)."""
    verb_forms, verb_objects, object_verbs = world.verb_forms, world.verb_objects, world.object_verbs
    askable = askable_verbs(world)
    performed = scene.plan[:-1] if scene.routine else scene.plan
    objects = scene.objects
    out: dict[str, list[tuple[str, str, str, list[str]]]] = defaultdict(list)

    def ask(qtype, template, question, answer, pool, fallback, render) -> None:
        options = _choices(answer, pool, fallback, rng)
        if options:
            out[qtype].append((template, question, render(answer), [render(o) for o in options]))

    def objects_for(verb: str) -> list[str]:
        return [o for o in objects if o in verb_objects[verb]]

    def verb_phrase(obj: str, form: int):
        return lambda verb: _phrase(world.action(verb, obj), form)

    by_verb: dict[str, set[str]] = defaultdict(set)
    by_object: dict[str, set[str]] = defaultdict(set)
    for a in performed:
        by_verb[a.verb].add(a.obj)
        by_object[a.obj].add(a.verb)
    # Interaction: the only object a verb was applied to, the only verb an object received
    for verb, objs in by_verb.items():
        if verb in askable and len(objs) == 1:
            ask(
                "Interaction",
                "T1",
                f"Which object was {verb_forms[verb][2]} by the person?",
                next(iter(objs)),
                objects_for(verb),
                verb_objects[verb],
                _object,
            )
    for obj, verbs in by_object.items():
        if len(object_verbs[obj]) >= MIN_CANDIDATES and len(verbs) == 1:
            ask(
                "Interaction",
                "T2",
                f"What did the person do with the {obj}?",
                next(iter(verbs)),
                [],
                tuple(object_verbs[obj]),
                verb_phrase(obj, 1),
            )
    # Sequence: the neighbours of an action that occurs once
    occurrences = Counter(performed)
    once = [i for i, a in enumerate(performed) if occurrences[a] == 1]
    for i in once:
        a = performed[i]
        for j, word, templates in ((i + 1, "after", ("T1", "T3")), (i - 1, "before", ("T2", "T4"))):
            if not 0 <= j < len(performed):
                continue
            b = performed[j]
            if b.verb in askable:
                ask(
                    "Sequence",
                    templates[0],
                    f"Which object did the person {b.forms[0]} {word} they {a.phrase(1)}?",
                    b.obj,
                    objects_for(b.verb),
                    verb_objects[b.verb],
                    _object,
                )
            ask(
                "Sequence",
                templates[1],
                f"What happened {word} the person {a.phrase(1)}?",
                b,
                [p for p in performed if p != a],
                world.actions,
                lambda x: _phrase(x, 1),
            )
    # Prediction: the action the repeated routine says comes next
    if scene.routine:
        nxt = scene.plan[-1]
        if len(object_verbs[nxt.obj]) >= MIN_CANDIDATES:
            ask(
                "Prediction",
                "T1",
                f"What will the person do next with the {nxt.obj}?",
                nxt.verb,
                [],
                tuple(object_verbs[nxt.obj]),
                verb_phrase(nxt.obj, 0),
            )
        if nxt.verb in askable:
            ask(
                "Prediction",
                "T2",
                f"Which object would the person {nxt.forms[0]} next?",
                nxt.obj,
                objects_for(nxt.verb),
                verb_objects[nxt.verb],
                _object,
            )

    # Feasibility: the one reachable object that supports a verb
    def ask_reachable(template: str, reachable: list[str], exclude: str | None, when: str) -> None:
        usable = [o for o in reachable if o != exclude]
        verbs = [v for v in askable if sum(o in verb_objects[v] for o in usable) == 1]
        if verbs:
            verb = rng.choice(verbs)
            (obj,) = [o for o in usable if o in verb_objects[verb]]
            elsewhere = tuple(o for o in verb_objects[verb] if o not in usable)
            ask(
                "Feasibility",
                template,
                f"Which object is the person able to {verb_forms[verb][0]} {when}?",
                obj,
                [o for o in objects_for(verb) if o not in usable],
                elsewhere,
                _object,
            )

    for i in once:
        a = performed[i]
        ask_reachable("T1", scene.stations[scene.station_of(a.obj)], a.obj, f"after they {a.phrase(1)}")
    final = next((s.station for s in reversed(states) if s.station is not None), None)
    if final is not None:
        ask_reachable("T2", scene.stations[final], None, "at the end")
    return out


def generate_split(
    n_questions: int,
    rng: random.Random,
    writer: StarWriter,
    taken: set[str],
    numbers: Counter,
    max_per_type: int,
    renames: str | None = None,
    worlds: Sequence[World] = (HOUSEHOLD,),
) -> list[dict]:
    """STAR question records until each type holds a quarter of ``n_questions``. ``taken`` (video
    ids) and ``numbers`` (question numbers per type) are shared by the splits, so that no video and no
    question id appears in two of them. ``renames`` (objects | verbs): each episode renames all of
    them to held-out words (:func:`draw_renaming`), in its graphs, questions, answers and choices.
    ``worlds``: the places, objects and verbs each episode is drawn from (one of them at random)."""
    quota = {t: n_questions // 4 + (1 if i < n_questions % 4 else 0) for i, t in enumerate(QUESTION_TYPES)}
    records: list[dict] = []
    while any(quota.values()):
        world = worlds[0] if len(worlds) == 1 else rng.choice(worlds)  # one world draws no number: splits stay
        scene = make_scene(rng, world)
        states = simulate(scene, rng)
        questions = make_questions(scene, states, rng, world)
        if not any(quota[t] and questions.get(t) for t in QUESTION_TYPES):
            continue
        rename = draw_renaming(renames, rng) if renames else NO_RENAMING
        support = {}
        for station in scene.stations:
            base = station[0]
            for item in station[1:]:
                support[item] = (rng.choice(SUPPORT), base)
        frame = rng.randint(0, 400)
        situations = []
        pace = rng.lognormvariate(0.0, 0.6)  # how many frames a state lasts, per episode
        for state in states:
            hold = 1 + int(rng.expovariate(1.0) * pace)
            situation = writer.situation(scene, state, support, rng, rename, world)
            for _ in range(hold):
                situations.append((f"{frame:06d}", situation))
                frame += rng.randint(3, 12)
        order = list(range(len(situations)))
        rng.shuffle(order)  # STAR files do not list frames in order
        video_id = new_video_id(rng, taken)
        start, end = int(situations[0][0]) / 30.0, int(situations[-1][0]) / 30.0
        for qtype in QUESTION_TYPES:
            candidates = questions.get(qtype, [])
            rng.shuffle(candidates)
            for template, question, answer, choices in candidates[: min(max_per_type, quota[qtype])]:
                quota[qtype] -= 1
                numbers[qtype] += 1
                records.append(
                    {
                        "question_id": f"{qtype}_{template}_{numbers[qtype]}",
                        "question": rename.text(question),
                        "answer": rename.text(answer),
                        "choices": [{"choice_id": i, "choice": rename.text(c)} for i, c in enumerate(choices)],
                        "video_id": video_id,
                        "start": round(start, 2),
                        "end": round(end, 2),
                        "situations": {situations[i][0]: situations[i][1] for i in order},
                    }
                )
    return records


def write_sample(
    out: str | Path,
    seed: int,
    split_sizes: dict[str, int],
    per_type: int = 2,
    taken: set[str] | None = None,
    worlds: Mapping[str, Sequence[World]] | None = None,
) -> dict[str, int]:
    """Writes ``STAR_{split}.json`` and ``mapping_annotations/`` into ``out`` (replaced atomically);
    each episode gets at most ``per_type`` questions of each type. Every split draws from its own
    random stream (seeded by ``seed`` and its name), so adding a split changes none of the others.
    The splits named in ``NOVEL_SPLITS`` rename their objects or verbs to held-out words; a split
    named in ``worlds`` is drawn from those worlds instead of the household. The video ids used are
    added to ``taken``, for a second dataset of the same sample."""
    writer = StarWriter()
    taken = set() if taken is None else taken
    numbers: Counter = Counter()
    sizes = {}
    with atomic_dir(out) as tmp:
        for split, n in split_sizes.items():
            rng = random.Random(f"{seed}/{split}")
            drawn_from = (worlds or {}).get(split, (HOUSEHOLD,))
            records = generate_split(n, rng, writer, taken, numbers, per_type, NOVEL_SPLITS.get(split), drawn_from)
            (tmp / f"STAR_{split}.json").write_text(json.dumps(records), encoding="utf-8")
            sizes[split] = len(records)
        mapping = tmp / "mapping_annotations"  # after the splits: the held-out words have their ids
        mapping.mkdir()
        for name, text in writer.mapping_files().items():
            (mapping / name).write_text(text, encoding="utf-8")
    return sizes


def answer_prior_accuracy(train: list[dict], evaluate: list[dict]) -> dict[str, float]:
    """Accuracy per type of the best question-only guess: the most frequent training answer for the
    same question text (else for the same template), scored on ``evaluate``."""
    by_text: dict[str, Counter] = defaultdict(Counter)
    by_template: dict[str, Counter] = defaultdict(Counter)
    for r in train:
        answer = normalize_answer(r["answer"])
        by_text[r["question"]][answer] += 1
        by_template[r["question_id"].rsplit("_", 1)[0]][answer] += 1
    hits: dict[str, list[int]] = defaultdict(list)
    for r in evaluate:
        counter = by_text.get(r["question"]) or by_template[r["question_id"].rsplit("_", 1)[0]]
        guess = counter.most_common(1)[0][0] if counter else ""
        hits[r["question_id"].split("_", 1)[0]].append(int(guess == normalize_answer(r["answer"])))
    return {t: sum(h) / len(h) for t, h in sorted(hits.items())}
