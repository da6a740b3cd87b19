"""A question's temporal clause: the event it names as the anchor of *before*, *after*, *while* ...

*Did they open the door before or after they held the towel?* asks where one event lies relative to
another. One text embedding of the whole sentence matches both events equally; split at the
connective, the head (*Did they open the door*) says what to look for and the anchor (*they held the
towel*) says which frames the answer is relative to (:class:`dygenc.model.temporal.AnchorTime`).
"""

from __future__ import annotations

import re

# English subordinators of time (and *than*, the anchor of a comparison), the two-way choice first
CONNECTIVE = re.compile(r"\b(?:before or after|after or before|before|after|while|when|until|since|than)\b", re.I)


def split_anchor(question: str) -> tuple[str, str]:
    """(head, anchor): the question before its first connective and the event after it, without the
    punctuation around them; ``(question, "")`` where there is no connective or either side is empty
    (*When did they sit down?*)."""
    found = CONNECTIVE.search(question)
    if found is None:
        return question, ""
    head, anchor = question[: found.start()].strip(" ,;?"), question[found.end() :].strip(" ,;?.!")
    if not head or not anchor:
        return question, ""
    return head, anchor


def clause_texts(question: str) -> list[str]:
    """The strings :func:`split_anchor` makes of a question that has an anchor (none without one)."""
    head, anchor = split_anchor(question)
    return [head, anchor] if anchor else []
