"""The Source protocol: a context manager and an iterator of frozen, timestamped records.

Simulators (`devices.em.SimulatedEMTracker`, replay of a recording) and real adapters (NDI, OpenIGTLink)
implement the same protocol, so the pipeline cannot tell them apart:

    with source:
        for sample in source:   # TrackingSample / VideoFrame ...
            ...
"""

from __future__ import annotations

from typing import Iterator, Protocol, TypeVar, runtime_checkable

T_co = TypeVar("T_co", covariant=True)


@runtime_checkable
class Source(Protocol[T_co]):
    def __enter__(self) -> "Source[T_co]": ...

    def __exit__(self, *exc) -> None: ...

    def __iter__(self) -> Iterator[T_co]: ...
