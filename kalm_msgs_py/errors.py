"""The one error type of the conversion layer: it always names the offending field."""


class MessageFormatError(ValueError):
    """A message (or array) cannot be converted; `field` says which part is wrong."""

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")
