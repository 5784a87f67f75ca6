"""The unit of a report: one analysis gives one Section; the writers render a list of them.

A section owns its figures (PNG files it wrote into the output folder, referenced by
relative path), tables, plain-word verdicts and a JSON-able data dict for summary.json.
"""

from __future__ import annotations

import dataclasses
from typing import Any


@dataclasses.dataclass
class Figure:
    path: str  # file name relative to the report's output folder
    caption: str


@dataclasses.dataclass
class Table:
    caption: str
    columns: list[str]
    rows: list[list[Any]]


@dataclasses.dataclass
class Section:
    key: str  # short id, the key of this section in summary.json
    title: str
    text: str = ""  # Markdown paragraphs
    figures: list[Figure] = dataclasses.field(default_factory=list)
    tables: list[Table] = dataclasses.field(default_factory=list)
    verdicts: list[str] = dataclasses.field(default_factory=list)
    data: dict = dataclasses.field(default_factory=dict)  # JSON-able
