"""Texts of human clips: HumanML3D captions, sidecar files, keyword retrieval and exclusion.

Three sources of text reach a ``HumanClip`` (``protos.human.TextSpan``: text, start_s, end_s):

* HumanML3D caption files (``texts/<stem>.txt``): one caption per line,
  ``caption#tokens#start#end`` with start/end in seconds; ``0.0#0.0`` (or ``nan``) means the
  whole clip (``read_humanml3d_texts``).
* A sidecar next to any clip file, same stem (``read_sidecar_texts``): ``<stem>.json`` — either
  ``{"texts": [...]}`` or a bare list, whose items are strings (whole clip) or objects
  ``{"text": str, "start_s": float, "end_s": float | null}`` — or ``<stem>.txt``, one caption per
  line (lines in HumanML3D's ``#`` layout are parsed as such). JSON wins when both exist.
* Keyword retrieval over timestamped annotations (paper §III-A, Nymeria: ``"drawer"``,
  ``"open"``, ``"cabinet"``): the annotations whose text contains a keyword become segments of
  the clip (``segment_by_keywords``).

The feasibility filter (paper §III-A, after PHC) drops clips whose texts or name mention a
motion that needs environment context the robot will not have (``exclusion_reason``).
Keywords match whole words (a multi-word keyword matches that word sequence), case-insensitively.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
from collections.abc import Iterable, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from protos.errors import InvalidInput
from protos.human import HumanClip, TextSpan

__all__ = [
    "DEFAULT_EXCLUDE_KEYWORDS",
    "TextOptions",
    "exclusion_reason",
    "match_keyword",
    "parse_humanml3d_line",
    "read_humanml3d_texts",
    "read_sidecar_texts",
    "retrieve_segments",
    "segment_by_keywords",
    "sidecar_path",
]

logger = logging.getLogger(__name__)

DEFAULT_EXCLUDE_KEYWORDS: tuple[str, ...] = (
    "treadmill",
    "stairs",
    "staircase",
    "upstairs",
    "downstairs",
    "ladder",
    "escalator",
    "lying",
    "lie",
    "lies",
    "laying",
    "prone",
    "supine",
    "crawl",
    "crawls",
    "crawling",
    "swim",
    "swims",
    "swimming",
    "bicycle",
    "bike",
    "cycling",
    "horse",
    "skateboard",
    "skating",
    "skiing",
    "trampoline",
    "monkey bars",
    "rope",
    "hanging",
)
"""Motions infeasible without environment context (paper §III-A, following PHC/UHC's filters):
a moving belt (treadmill), stairs and ladders we have no model of, ground-lying and crawling
(whole-body floor contact), water, vehicles and apparatus, hanging from something. Our curated
list (neither paper publishes its list); configurable via ``exclusion_reason(keywords=...)``."""


class TextOptions(BaseModel):
    """How readers attach texts to clips (part of ``FormatOptions``)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    sidecar: bool = True
    """Read ``<stem>.json`` / ``<stem>.txt`` next to each clip file (``read_sidecar_texts``)."""
    keywords: tuple[str, ...] = ()
    """Keyword retrieval: when non-empty, a reader returns only the segments whose annotation
    matches one of these words (whole word, case-insensitive), one clip per annotation."""
    pad_s: float = Field(default=0.0, ge=0.0, le=10.0)
    """Seconds added before and after each retrieved segment (clipped to the clip)."""


@lru_cache(maxsize=256)
def _keyword_pattern(keyword: str) -> re.Pattern[str]:
    words = keyword.split()
    if not words:
        raise InvalidInput("keywords", "empty keyword")
    body = r"\s+".join(re.escape(w) for w in words)
    return re.compile(rf"(?<!\w){body}(?!\w)", re.IGNORECASE)


def match_keyword(text: str, keywords: Iterable[str]) -> str | None:
    """The first keyword (in ``keywords`` order) that occurs in ``text`` as a whole word.

    Args:
        text: Any text.
        keywords: Words or word sequences ("monkey bars"); case is ignored.

    Returns:
        The matching keyword as given, or None.
    """
    for kw in keywords:
        if _keyword_pattern(kw).search(text):
            return kw
    return None


def _name_words(name: str) -> str:
    """A file or clip name as words: ``"Treadmill_run-03"`` → ``"Treadmill run 03"``."""
    return re.sub(r"[_\-./]+", " ", name)


def exclusion_reason(
    clip: HumanClip | Iterable[str | TextSpan],
    keywords: Sequence[str] = DEFAULT_EXCLUDE_KEYWORDS,
    *,
    include_name: bool = True,
) -> str | None:
    """Feasibility filter: the keyword that excludes a clip, or None to keep it.

    Args:
        clip: A clip (its texts, and its name and source when ``include_name``), or texts.
        keywords: Exclusion keywords; ``DEFAULT_EXCLUDE_KEYWORDS`` by default.
        include_name: Also search the clip's name and source (``_``/``-`` read as spaces), since
            AMASS names carry the activity (``"treadmill_norm"``).

    Returns:
        The matched keyword (the reason), or None.
    """
    if isinstance(clip, HumanClip):
        texts = [t.text for t in clip.texts]
        if include_name:
            texts += [_name_words(clip.name), _name_words(clip.source)]
    else:
        texts = [t.text if isinstance(t, TextSpan) else str(t) for t in clip]
    for text in texts:
        hit = match_keyword(text, keywords)
        if hit is not None:
            return hit
    return None


def _span(text: str, start_s: float, end_s: float | None, where: str) -> TextSpan:
    """A validated span: 0 ≤ start < end; (0, 0) or (0, None) means the whole clip."""
    if not text.strip():
        raise InvalidInput("texts", f"{where}: empty text")
    if not math.isfinite(start_s) or start_s < 0:
        raise InvalidInput("texts", f"{where}: start {start_s} must be a finite number >= 0")
    if end_s is not None and (not math.isfinite(end_s) or end_s < 0):
        raise InvalidInput("texts", f"{where}: end {end_s} must be a finite number >= 0")
    if end_s is not None and start_s == 0.0 and end_s == 0.0:
        end_s = None
    if end_s is not None and end_s <= start_s:
        raise InvalidInput("texts", f"{where}: end {end_s} s is not after start {start_s} s")
    return TextSpan(text.strip(), float(start_s), None if end_s is None else float(end_s))


def parse_humanml3d_line(line: str, where: str = "line") -> TextSpan:
    """One HumanML3D caption line, ``caption#tokens#start#end`` (times in s; ``nan`` ⇒ 0).

    Raises:
        InvalidInput: Not four ``#``-separated fields, or times that are not numbers.
    """
    parts = line.rstrip("\r\n").split("#")
    if len(parts) != 4:
        raise InvalidInput("texts", f"{where}: expected 'caption#tokens#start#end', got {line.strip()!r}")
    caption, _tokens, start, end = parts
    try:
        t0, t1 = float(start or 0.0), float(end or 0.0)
    except ValueError:
        raise InvalidInput("texts", f"{where}: start/end {start!r}/{end!r} are not numbers") from None
    t0 = 0.0 if math.isnan(t0) else t0
    t1 = 0.0 if math.isnan(t1) else t1
    return _span(caption, t0, t1, where)


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InvalidInput("texts", f"{path.name} is not UTF-8 text") from None


def read_humanml3d_texts(path: Path) -> list[TextSpan]:
    """Every caption of a HumanML3D ``texts/<stem>.txt`` file (blank lines skipped).

    Raises:
        InvalidInput: A malformed line (named by file and line number).
    """
    spans = []
    for i, line in enumerate(_read_text(path).splitlines(), start=1):
        if line.strip():
            spans.append(parse_humanml3d_line(line, f"{path.name}:{i}"))
    return spans


def sidecar_path(clip_path: Path) -> Path | None:
    """The sidecar text file of a clip file: ``<stem>.json``, else ``<stem>.txt``, else None."""
    for suffix in (".json", ".txt"):
        candidate = clip_path.with_suffix(suffix)
        if candidate != clip_path and candidate.is_file():
            return candidate
    return None


def _json_item(item: Any, where: str) -> TextSpan:
    if isinstance(item, str):
        return _span(item, 0.0, None, where)
    if not isinstance(item, dict) or not isinstance(item.get("text"), str):
        raise InvalidInput("texts", f"{where}: expected a string or an object with a 'text' string")
    extra = set(item) - {"text", "start_s", "end_s"}
    if extra:
        raise InvalidInput("texts", f"{where}: unknown keys {sorted(extra)} (allowed: text, start_s, end_s)")
    start, end = item.get("start_s", 0.0), item.get("end_s")
    for key, value in (("start_s", start), ("end_s", end)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise InvalidInput("texts", f"{where}: {key} must be a number, got {value!r}")
    return _span(item["text"], float(start or 0.0), None if end is None else float(end), where)


def read_sidecar_texts(path: Path) -> list[TextSpan]:
    """Texts from a sidecar ``.json`` or ``.txt`` file (layouts in the module doc).

    Raises:
        InvalidInput: Unreadable or malformed file, naming the file and the item.
    """
    raw = _read_text(path)
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise InvalidInput("texts", f"{path.name} is not valid JSON ({exc})") from None
        if isinstance(data, dict):
            if set(data) != {"texts"} or not isinstance(data["texts"], list):
                raise InvalidInput("texts", f"{path.name}: expected {{'texts': [...]}} or a list")
            data = data["texts"]
        if not isinstance(data, list):
            raise InvalidInput("texts", f"{path.name}: expected {{'texts': [...]}} or a list")
        return [_json_item(item, f"{path.name}[{i}]") for i, item in enumerate(data)]
    spans = []
    for i, line in enumerate(raw.splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path.name}:{i}"
        spans.append(
            parse_humanml3d_line(line, where) if line.count("#") == 3 else _span(line, 0.0, None, where)
        )
    return spans


def retrieve_segments(spans: Iterable[TextSpan], keywords: Sequence[str]) -> list[tuple[TextSpan, str]]:
    """Keyword retrieval: the annotations that mention one of ``keywords``, with the keyword.

    Args:
        spans: Annotations (timestamped or whole-clip).
        keywords: Words to look for (whole words, case-insensitive).

    Returns:
        (annotation, matched keyword) pairs in the order of ``spans``, duplicates removed.
    """
    out: list[tuple[TextSpan, str]] = []
    seen: set[TextSpan] = set()
    for span in spans:
        hit = match_keyword(span.text, keywords)
        if hit is not None and span not in seen:
            seen.add(span)
            out.append((span, hit))
    return out


def segment_by_keywords(clip: HumanClip, keywords: Sequence[str], pad_s: float = 0.0) -> list[HumanClip]:
    """Cut a clip into the segments whose annotation matches a keyword (paper §III-A, Nymeria).

    Each matching annotation gives one clip covering ``[start_s - pad_s, end_s + pad_s]``
    (clipped to the clip) whose only text is that annotation, spanning the whole segment. The
    matched keyword goes to ``meta["keyword"]``. Segments shorter than two frames are skipped.

    Args:
        clip: The clip, with timestamped ``texts``.
        keywords: Retrieval keywords.
        pad_s: Context added on both sides, seconds.

    Returns:
        The segments, named ``<clip>_<keyword>_<k>`` (k counts from 0 in time order).
    """
    out: list[HumanClip] = []
    hits = sorted(
        retrieve_segments(clip.texts, keywords), key=lambda h: (h[0].start_s, h[0].end_s or math.inf)
    )
    bare = dataclasses.replace(clip, texts=())
    for k, (span, keyword) in enumerate(hits):
        start = max(0.0, span.start_s - pad_s)
        end = min(clip.duration_s, (clip.duration_s if span.end_s is None else span.end_s) + pad_s)
        slug = re.sub(r"\W+", "-", keyword.lower()).strip("-")
        try:
            seg = bare.segment(start, end, name=f"{clip.name}_{slug}_{k}")
        except InvalidInput:
            logger.warning(
                "%s: annotation %r at [%.2f, %.2f] s is too short; skipped", clip.name, span.text, start, end
            )
            continue
        out.append(
            dataclasses.replace(seg, texts=(TextSpan(span.text),), meta={**seg.meta, "keyword": keyword})
        )
    return out
