"""extract_final_subgoal: the final subgoal of a chain-of-thought completion."""

from __future__ import annotations

import pytest

from lgrl_shared.grammar import extract_final_subgoal, parse_subgoal

COT = """The mission is to pick up the purple box. The box is behind the locked purple door.
I do not carry anything, and the purple key is 2 steps ahead.
So first I need the key.
pick up the purple key"""

CASES = [
    (COT, "pick up the purple key"),
    ("Reasoning: the door is locked.\nSubgoal: open the purple door\n", "open the purple door"),
    ("Step 1: think.\n**Final subgoal:** go to the green ball", "go to the green ball"),
    ("Step 1: think.\n**Final subgoal:**\n\n  pick up the key  \n", "pick up the key"),
    ("subgoal: go to the key\nmore thoughts\nFinal Subgoal - drop the key\nThanks!", "drop the key"),
    ('I will go for the key.\n{"reasoning": "key first", "subgoal": "pick up the yellow key"}', "pick up the yellow key"),
    ('```json\n{\n  "subgoal": "open the red door",\n  "plan": ["open the red door", "go to the ball"]\n}\n```\nDone.',
     "open the red door"),
    ('{"subgoal": "go to the door"} then later {"subgoal": "go to the blue box"}', "go to the blue box"),
    ('{"answer": {"subgoal": {"text": "search for the grey key"}}}', "search for the grey key"),
    ('Broken {"subgoal": "go to the red key" and no end\nSubgoal: go to the red key', "go to the red key"),
    # SmolLM2 under llama.cpp's schema grammar: raw newlines and a "Subgoal:" line inside the reasoning
    ('{ "reasoning": "The next subgoal is: { 10} Subgoal: <subgoal>\n\nSubgoal: 92\n\nThe goal is to pick a" ,'
     '"subgoal" :"pick up the blue key"}', "pick up the blue key"),
    ("<think>Subgoal: go to the wrong thing</think>\nSubgoal: pick up the ball", "pick up the ball"),
    ("just one line", "just one line"),
    ("line one\n\n- go to the goal\n\n\n", "go to the goal"),
    ("", ""),
    ("   \n\n  \t", ""),
]


@pytest.mark.parametrize(("completion", "expected"), CASES)
def test_extract_final_subgoal(completion: str, expected: str) -> None:
    assert extract_final_subgoal(completion) == expected


def test_extracted_subgoals_parse() -> None:
    for completion, expected in CASES:
        if expected and expected != "just one line" and "thing" not in expected:
            assert parse_subgoal(extract_final_subgoal(completion)).text == parse_subgoal(expected).text


def test_many_braces_stay_fast() -> None:
    import time

    text = '{"subgoal": ' * 5000 + '"x"'
    start = time.perf_counter()
    assert extract_final_subgoal(text) == text.splitlines()[-1].strip()
    assert time.perf_counter() - start < 1.0
