"""The reward verl scores ``prepare.py``'s rows with (``reward.custom_reward_function``):

    reward.custom_reward_function.path=examples/verl/reward.py
    reward.custom_reward_function.name=compute_score

1.0 when the number the completion gives (``ppobr_trl.chat_arith.extract_answer``: "71",
"23 + 48 = 71", "The answer is 71." all give 71) is the sum, plus ``format_bonus`` when the
completion is the number alone; else 0. The same scoring as the ``lm-pretrained`` suite's.
"""

from __future__ import annotations

from typing import Any


def compute_score(data_source: str, solution_str: str, ground_truth: str, extra_info: Any = None,
                  format_bonus: float = 0.2, **_: Any) -> float:
    from ppobr_trl.chat_arith import extract_answer, format_reward

    if data_source != "ppobr/chat_arith":
        raise ValueError(f"reward.py scores ppobr/chat_arith rows only, got data_source={data_source!r}")
    right = extract_answer(solution_str) == int(ground_truth)
    return float(right) + format_bonus * format_reward([""], [solution_str])[0]
