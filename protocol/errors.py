"""Typed errors of the contract between plant and ground controller."""


class SystemConfigError(ValueError):
    """A system description is invalid. The message names the field and the fix."""

    def __init__(self, field: str, problem: str, source: str = ""):
        where = f" in {source}" if source else ""
        super().__init__(f"{field}{where}: {problem}")
        self.field = field
        self.problem = problem
        self.source = source


class StateError(ValueError):
    """A state (or a sample of one) is malformed: wrong shape, not finite, off its manifold."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"state.{field}: {problem}")
        self.field = field
        self.problem = problem
