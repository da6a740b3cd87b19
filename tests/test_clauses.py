import pytest

from dygenc.data.clauses import clause_texts, split_anchor


@pytest.mark.parametrize(
    "question, head, anchor",
    [
        (
            "Did they open the door before or after they held the towel?",
            "Did they open the door",
            "they held the towel",
        ),
        ("What did they do after taking the phone?", "What did they do", "taking the phone"),
        (
            "Were they looking at the clothes while closing the fridge?",
            "Were they looking at the clothes",
            "closing the fridge",
        ),
        (
            "Which object was put down by the person before they took the cup?",
            "Which object was put down by the person",
            "they took the cup",
        ),
        (
            "Was she holding the shoe for longer than she was sweeping?",
            "Was she holding the shoe for longer",
            "she was sweeping",
        ),
    ],
)
def test_a_temporal_clause_splits_the_question_at_its_connective(question, head, anchor):
    assert split_anchor(question) == (head, anchor)
    assert clause_texts(question) == [head, anchor]


@pytest.mark.parametrize(
    "question", ["Were they sitting on a chair first?", "When did they sit down?", "What did they do after?"]
)
def test_a_question_without_both_sides_has_no_anchor(question):
    assert split_anchor(question) == (question, "")
    assert clause_texts(question) == []
