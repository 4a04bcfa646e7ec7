"""The project's error type for bad input: what a user can fix, said in one line.

Every command-line mistake (a missing file, a malformed record, a config value of the wrong type, an output folder
that holds something else) raises `UserError` (or a subclass: `image_files.ImageFileError`, `frames.InputError`,
`bench.BenchError`, `tfds_builder.RecordError`) with a message that names the file, record, field or flag. The `sp-jax`
command prints it as `sp-jax COMMAND: error: MESSAGE` and exits 2; `sp-jax --debug ...` (or `SP_JAX_DEBUG=1`) shows
the traceback instead. Anything else that escapes is a bug and keeps its traceback.
"""

from __future__ import annotations


class UserError(ValueError):
    """Bad input or usage; the message names the file / record / field / flag and says what is expected."""
