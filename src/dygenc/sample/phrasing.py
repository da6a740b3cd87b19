"""Surface forms of the sample's questions: one question, several wordings.

A template renders one canonical text ("Did they take the cup after opening the door?"); each
:class:`Rule` here finds a phrase in it and offers other words for it: the subject (*they* / *the
person* / *someone*), verbs (*taking* / *picking up* / *grabbing*), connectives (*right after* /
*immediately after*, *first* / *at first*), an action as a gerund or a clause (*after taking the
cup* / *after they took the cup*), the passive (*Was the cup taken?*), two verbs on one thing
(*Did they open the laptop or close it?* / *Did they open or close the laptop?*), the first or last
thing they did. Every rule may keep some of its forms *held out*: training and test questions are
worded with the trained forms only, and the ``novel_phrasing`` split asks the test questions again
with a held-out form wherever a rule has one, so the accuracy lost there is what a new wording costs.
"""

from __future__ import annotations

import random
import re
from dataclasses import dataclass

from dygenc.sample.world import GERUND, HOUSEHOLD, PLURAL, VERB_FORMS


@dataclass(frozen=True)
class Rule:
    """A phrase (a regular expression) and the words that may stand for it: ``trained[0]`` is the
    canonical form (none: the phrase holds a held-out word, so only held-out questions have it); a
    form may name the pattern's groups (``{w}``), and ``{Be}``, the past of *to be* that agrees
    with the group ``o`` (the thing acted on)."""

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
    (r"\bthey did\b", "{subject} did"),
)

# "after taking the cup" / "after they took the cup": an action named by its gerund or as a clause
CLAUSES = tuple(
    Rule(rf"\b(?P<w>before|after) {gerund}\b", (f"{{w}} {gerund}", f"{{w}} they {VERB_FORMS[verb][1]}"))
    for verb, gerund in GERUND.items()
)

# "Did they open the laptop or close it?" / "Did they open or close the laptop?"
TWO_VERBS = tuple(
    Rule(
        rf"^Did they (?P<a>.+?) the (?P<o>[^?]+?) or {HOUSEHOLD.it_phrase(verb)}\?$",
        (f"Did they {{a}} the {{o}} or {HOUSEHOLD.it_phrase(verb)}?", f"Did they {{a}} or {forms[0]} the {{o}}?"),
    )
    for verb, forms in VERB_FORMS.items()
)

THE_FIRST_THING = (
    Rule(r"^What did they do (?P<n>first|last)\?$", ("What did they do {n}?", "What was the {n} thing they did?")),
    Rule(r"^Were they (?P<a>[^?]+) (?P<n>first|last)\?$", ("Were they {a} {n}?", "Was {a} the {n} thing they did?")),
)

VERBS = (
    # each form keeps its gerund / base pair: a question names one lemma once or twice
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
)

# the participle of each base form that takes an object (VERB_FORMS' and the verb rules' own): not
# the verbs of a preposition (*sit on*: "was the chair sat on")
PARTICIPLES = {
    forms[0]: forms[2] for verb, forms in VERB_FORMS.items() if " " not in forms[0] or verb in HOUSEHOLD.separable
} | {"pick up": "picked up", "lay down": "laid down"}
HELD_OUT_PARTICIPLES = {
    "grab": "grabbed",
    "place": "placed",
    "shut": "shut",
    "switch on": "switched on",
    "carry": "carried",
}
THING = r"(?:(?! or )[^?])+?"  # an object's name, not a choice of two
WHEN = r"(?: (?:before|after|while) [^?]*)?"  # the rest of a question that has a temporal clause


def _passives(base: str, participle: str, trained: bool) -> tuple[Rule, Rule]:
    """ "Did they take the cup (after ...)?" / "Was the cup taken (after ...)?", held out "Did the cup
    get taken?"; "What did they take?" / "What was taken?", held out "What got taken?". A held-out
    verb's own rules have no trained forms: no training question holds the verb."""
    return (
        Rule(
            rf"^Did they {base} the (?P<o>{THING}(?: or the {THING})?)(?P<rest>{WHEN})\?$",
            (f"Did they {base} the {{o}}{{rest}}?", f"{{Be}} the {{o}} {participle}{{rest}}?") if trained else (),
            (f"Did the {{o}} get {participle}{{rest}}?",),
        ),
        Rule(
            rf"^What did they {base}(?P<rest>{WHEN})\?$",
            (f"What did they {base}{{rest}}?", f"What was {participle}{{rest}}?") if trained else (),
            (f"What got {participle}{{rest}}?",),
        ),
    )


PASSIVES = tuple(
    rule
    for participles, trained in ((PARTICIPLES, True), (HELD_OUT_PARTICIPLES, False))
    for base, participle in participles.items()
    for rule in _passives(base, participle, trained)
)

# the order matters: a verb is reworded before the passive takes its participle
RULES = (
    CLAUSES
    + TWO_VERBS
    + THE_FIRST_THING
    + VERBS
    + PASSIVES
    + (
        # connectives
        Rule(r"\bright after\b", ("right after", "immediately after", "after"), ("directly after",)),
        Rule(r"\bjust before\b", ("just before", "right before", "before"), ("immediately before",)),
        Rule(r" first\?$", (" first?", " at first?"), (" to begin with?",)),
        Rule(r" last\?$", (" last?", " at the end?"), (" in the end?",)),
        Rule(r"\bfor longer\b", ("for longer", "for a longer time"), ("for more time",)),
    )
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
            out = re.sub(rule.pattern, lambda m, f=form: _fill(f, m), out)
    if subject is not None:
        for pattern, form in SUBJECT_PLACES:
            filled = form.format(subject=subject.name, be=subject.be, Be=subject.be.capitalize())
            out = re.sub(pattern, lambda _m, f=filled: f, out)
    return out


def _fill(form: str, match: re.Match) -> str:
    fields = match.groupdict()
    if "o" in fields:
        fields["Be"] = "Were" if fields["o"] in PLURAL else "Was"
    return form.format(**fields)


def _subject(text: str) -> bool:
    return any(re.search(pattern, text) for pattern, _ in SUBJECT_PLACES)


def held_out_forms() -> list[str]:
    """Every held-out wording (a subject or a rule's form) as a regular expression, where a form's
    groups stand for any words: no training question holds one."""
    forms = [s.name for s in SUBJECTS_HELD_OUT] + [f.strip(" ?") for rule in RULES for f in rule.held_out]
    return sorted({".*?".join(re.escape(piece) for piece in re.split(r"\{\w+\}", f)) for f in forms})


def trained_forms() -> list[str]:
    """Every wording training questions may use, its groups left out (the open-vocabulary splits'
    held-out words are none of them: a test checks)."""
    forms = [s.name for s in SUBJECTS_TRAINED] + [f.strip(" ?") for rule in RULES for f in rule.trained]
    return sorted({re.sub(r"\{\w+\} ?", "", f) for f in forms})
