"""Surface forms of the sample's questions: one question, several wordings.

A template renders one canonical text ("Did they take the cup after opening the door?"); each
:class:`Rule` here finds a phrase in it and offers other words for it: the subject (*they* / *the
person* / *someone*), verbs (*taking* / *picking up* / *grabbing*), connectives (*right after* /
*immediately after*, *first* / *at first*), an action as a gerund or a clause (*after taking the
cup* / *after they took the cup*). Every rule keeps some of its forms *held out*: training
and test questions are worded with the trained forms only, and the ``novel_phrasing`` split asks the
test questions again with a held-out form wherever a rule has one, so the accuracy lost there is
what a new wording costs.
"""

from __future__ import annotations

import random
import re
from dataclasses import dataclass

from dygenc.sample.world import GERUND, VERB_FORMS


@dataclass(frozen=True)
class Rule:
    """A phrase (a regular expression) and the words that may stand for it: ``trained[0]`` is the
    canonical form; a form may name the pattern's groups (``{w}``)."""

    pattern: str
    trained: tuple[str, ...]
    held_out: tuple[str, ...] = ()


@dataclass(frozen=True)
class Subject:
    """Who the question is about, and the past of *to be* that agrees with it."""

    name: str
    be: str


SUBJECTS_TRAINED = (Subject("they", "were"), Subject("the person", "was"))
SUBJECTS_HELD_OUT = (Subject("someone", "was"),)

# The subject's places in the templates' texts, each with its own agreement.
SUBJECT_PLACES = (
    (r"\bDid they\b", "Did {subject}"),
    (r"\bdid they\b", "did {subject}"),
    (r"\bWere they\b", "{Be} {subject}"),
    (r"\bwere they\b", "{be} {subject}"),
    (r"\bthey were\b", "{subject} {be}"),
)

# "after taking the cup" / "after they took the cup": an action named by its gerund or as a clause
CLAUSES = tuple(
    Rule(rf"\b(?P<w>before|after) {gerund}\b", (f"{{w}} {gerund}", f"{{w}} they {VERB_FORMS[verb][1]}"))
    for verb, gerund in GERUND.items()
)

RULES = CLAUSES + (
    # verbs, each form keeps its gerund / base pair: a question names one lemma once or twice
    Rule(r"\btaking\b", ("taking", "picking up"), ("grabbing",)),
    Rule(r"\btake it\b", ("take it", "pick it up"), ("grab it",)),  # a particle verb's object goes between
    Rule(r"\btake\b(?! it\b)", ("take", "pick up"), ("grab",)),
    Rule(r"\bputting down\b", ("putting down", "laying down"), ("placing",)),
    Rule(r"\bput down\b", ("put down", "lay down"), ("place",)),
    Rule(r"\bclosing\b", ("closing",), ("shutting",)),
    Rule(r"\bclose\b", ("close",), ("shut",)),
    Rule(r"\bturning on\b", ("turning on",), ("switching on",)),
    Rule(r"\bturn on\b", ("turn on",), ("switch on",)),
    Rule(r"\bholding\b", ("holding",), ("carrying",)),
    Rule(r"\bhold\b", ("hold",), ("carry",)),
    # connectives
    Rule(r"\bright after\b", ("right after", "immediately after", "after"), ("directly after",)),
    Rule(r"\bjust before\b", ("just before", "right before", "before"), ("immediately before",)),
    Rule(r" first\?$", (" first?", " at first?"), (" to begin with?",)),
    Rule(r" last\?$", (" last?", " at the end?"), (" in the end?",)),
    Rule(r"\bfor longer\b", ("for longer", "for a longer time"), ("for more time",)),
)


def reword(text: str, rng: random.Random, held_out: bool = False) -> str:
    """``text`` in other words: each rule that matches takes one of its trained forms at random;
    with ``held_out``, a held-out form wherever the rule has one (and the subject a held-out one).
    The same phrase gets the same form throughout the question."""
    subject = (rng.choice(SUBJECTS_HELD_OUT) if held_out else rng.choice(SUBJECTS_TRAINED)) if _subject(text) else None
    out = text
    for rule in RULES:
        if re.search(rule.pattern, out):
            forms = rule.held_out if held_out and rule.held_out else rule.trained
            form = rng.choice(forms)
            out = re.sub(rule.pattern, lambda m, f=form: f.format(**m.groupdict()), out)
    if subject is not None:
        for pattern, form in SUBJECT_PLACES:
            filled = form.format(subject=subject.name, be=subject.be, Be=subject.be.capitalize())
            out = re.sub(pattern, lambda _m, f=filled: f, out)
    return out


def _subject(text: str) -> bool:
    return any(re.search(pattern, text) for pattern, _ in SUBJECT_PLACES)


def held_out_forms() -> list[str]:
    """Every held-out wording (a subject or a rule's form): no training question holds one."""
    forms = [s.name for s in SUBJECTS_HELD_OUT] + [f.strip(" ?") for rule in RULES for f in rule.held_out]
    return sorted(set(forms))


def trained_forms() -> list[str]:
    """Every wording training questions may use (the open-vocabulary splits' held-out words are
    none of them: a test checks)."""
    forms = [s.name for s in SUBJECTS_TRAINED] + [f.strip(" ?") for rule in RULES for f in rule.trained]
    return sorted({f.replace("{w} ", "") for f in forms})
