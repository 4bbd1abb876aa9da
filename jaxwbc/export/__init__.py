"""Export of the single-step controller with `jax.export`, and its loader.

    artifact   the file format: `export`, `save`, `export_to_file`, `read_header`
    loader     `load` (the checks, the deserialisation) and `LoadedController`
    packing    named views of the pytrees and the packed vectors of the calling convention
    command    `jaxwbc export`

Parameter files (`--params`) are `jaxwbc.params_file`.
"""

from jaxwbc.errors import ArtifactError
from jaxwbc.export.artifact import (
    FORMAT_VERSION,
    MAGIC,
    VARIANTS,
    build_function,
    export,
    export_to_file,
    read_header,
    save,
)
from jaxwbc.export.loader import LoadedController, bind_lapack_kernels, load

__all__ = [
    "FORMAT_VERSION",
    "MAGIC",
    "VARIANTS",
    "ArtifactError",
    "LoadedController",
    "bind_lapack_kernels",
    "build_function",
    "export",
    "export_to_file",
    "load",
    "read_header",
    "save",
]
