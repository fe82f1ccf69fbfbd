"""The engine's one error: GBP went wrong, with the iteration and what to try."""

from __future__ import annotations


class GBPDivergence(RuntimeError):
    """GBP went wrong: non-finite numbers, an indefinite belief, or a growing change of the means.

    Attributes
    ----------
    iteration : int
        The iteration at which it was detected.
    reason : str
    hint : str
    """

    def __init__(self, iteration: int, reason: str, hint: str):
        self.iteration, self.reason, self.hint = iteration, reason, hint
        super().__init__(f"GBP diverged at iteration {iteration}: {reason}. Try: {hint}")
