"""The contract between the orchestration and a data source.

A source kind (``synth``, ``hdd``, ``videos`` ...) is a class registered by
the project (see ``pipeline.project``).  The catalog entry's keys other than
``kind`` are validated against its ``Params`` dataclass.  ``clips()`` returns
the clips with their root identity; it may materialise data (SynthHDD is
generated on demand into ``env.workdir``) and may probe files, using
``env.file_identity`` (content hash cached by path, size and mtime/ETag) and
``env.cache`` (a small persistent JSON key-value store) so that repeated
listings stay cheap.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, MutableMapping, Protocol, Sequence

from pipeline.stage import Clip


@dataclass
class SourceEnv:
    name: str  # the source's name in the catalog
    workdir: str  # local directory owned by this source (generated data, probes)
    file_identity: Any  # callable(path: str) -> hex content digest, cached
    cache: MutableMapping[str, Any]  # persistent JSON-able cache, saved after listing
    catalog_dir: str  # directory of the catalog file (relative paths resolve here)


class Source(Protocol):
    kind: ClassVar[str]
    Params: ClassVar[type]

    def __init__(self, params: Any, env: SourceEnv) -> None: ...

    def clips(self) -> Sequence[Clip]: ...
