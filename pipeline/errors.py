"""The project's one exception type for bad input data."""

from __future__ import annotations


class InputError(Exception):
    """Bad input data: names the file, the field and the offending value, and the fix.

    Parameters
    ----------
    file : path of the offending file (or "<flight config>" etc.)
    field : key, topic, record or column that is wrong
    value : the offending value (repr is shown, truncated)
    problem : what is wrong with it
    fix : optional hint how to fix it
    """

    def __init__(self, file, field, value, problem, fix=None):
        self.file = str(file)
        self.field = str(field)
        self.value = value
        self.problem = problem
        self.fix = fix
        v = repr(value)
        if len(v) > 200:
            v = v[:200] + "..."
        msg = f"{self.file}: {self.field} = {v}: {problem}"
        if fix:
            msg += f" (fix: {fix})"
        super().__init__(msg)
