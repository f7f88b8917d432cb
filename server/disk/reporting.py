"""The one writer of ``BENCHMARKS.md``: each benchmark and evaluation owns a marked section of the file.

A section runs from ``<!-- bench:NAME:start -->`` to ``<!-- bench:NAME:end -->``; the command that
measures it replaces it in place (or appends it, the first time) and leaves every other section as it
was. :func:`write_section` also makes every section state where, how, when and from which tree it was
measured (:func:`provenance`: machine, command, date, commit), inserting under the section's heading
whichever of those lines the text does not carry already, so that no caller can leave them out.

Nothing but the title, :data:`HEADER` and the marked sections belongs in the file (the tests check
it): hand-written analysis lives in the docs and in dated notes under ``docs/notes/``.

This module sits below :mod:`disk.bench` and :mod:`disk.evaluation`, which both write sections.
"""

from __future__ import annotations

import os
import platform
import re
import subprocess
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path

HEADER = """# Benchmarks

Every section below is written by the command named in it, with the machine, the command, the date and the commit it
ran on (a section written before sections stated all four gains the missing ones at its next run); a run replaces
its own section and nothing else. Hand-written analysis lives in the docs
([docs/evaluation.md](docs/evaluation.md), [docs/triton.md](docs/triton.md)) and in dated notes ([docs/notes/](docs/notes/index.md)).
"""

# what every section states, in this order: each as a line ``- KEY: value`` of its first list
PROVENANCE = ("machine", "command", "date", "commit")
MARKER = re.compile(r"<!-- bench:([A-Za-z0-9_-]+):(start|end) -->")
_HEX = re.compile(r"[0-9a-f]{4,40}")


def machine() -> str:
    """The CPU (and the vector ISA torch's kernels use), cores, torch and its threads, Python, the OS."""
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import torch
    except ImportError:
        return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, {platform.system()} {platform.release()}"
    # the vector ISA torch's kernels use: it changes their speed and their float32 rounding, and the
    # CPU's name does not tell it (the VM of 2026-12-20 had AVX-512; a test whose bound held on the
    # earlier ones failed there unless oneDNN was held to AVX2)
    isa = torch.backends.cpu.get_cpu_capability()
    return (
        f"{cpu} ({isa}), {os.cpu_count()} cores, torch {torch.__version__} ({torch.get_num_threads()} threads), "
        f"Python {platform.python_version()}, {platform.system()} {platform.release()}"
    )


def git_commit(cwd: Path | None = None) -> str:
    """The short hash of the checkout's HEAD, ``" (dirty)"`` after it where tracked files differ from it
    (BENCHMARKS.md aside: the commands themselves write it, one section after another in one run);
    ``"unknown"`` where there is no git or no repository. ``cwd``: default, this package's directory
    (the code that ran, wherever the command was started)."""
    where = cwd if cwd is not None else Path(__file__).resolve().parent

    def git(*args: str) -> str:
        done = subprocess.run(["git", *args], cwd=where, capture_output=True, text=True, timeout=30, check=True)
        return done.stdout.strip()

    try:
        sha = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", ":(top)", ":(top,exclude)BENCHMARKS.md")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if not _HEX.fullmatch(sha):
        return "unknown"
    return sha + (" (dirty)" if dirty else "")


def stamp() -> dict[str, str]:
    """The machine, the UTC date and time and the commit of a measurement taken now: what a command
    saves with results it may render again later (``taken`` of :func:`write_section`)."""
    return {
        "machine": machine(),
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "commit": git_commit(),
    }


def provenance(command: str, taken: Mapping[str, str] | None = None) -> list[str]:
    """The lines every section states: machine, command, date, commit (``taken``: the :func:`stamp` of a
    measurement made earlier, a key absent giving ``unknown``; None: now)."""
    when = stamp() if taken is None else taken
    values = {**{k: when.get(k, "unknown") for k in ("machine", "date", "commit")}, "command": f"`{command}`"}
    return [f"- {key}: {values[key]}" for key in PROVENANCE]


def sections(text: str) -> dict[str, tuple[int, int]]:
    """The marked sections of ``text``: name -> (offset of its start marker, offset just past its end
    marker). A marker without its partner, a section inside another or a name used twice raises
    ValueError."""
    found: dict[str, tuple[int, int]] = {}
    open_: tuple[str, int] | None = None
    for m in MARKER.finditer(text):
        name, kind = m.group(1), m.group(2)
        if kind == "start":
            if open_ is not None:
                raise ValueError(f"section {name!r} starts inside section {open_[0]!r}")
            if name in found:
                raise ValueError(f"section {name!r} appears twice")
            open_ = (name, m.start())
        else:
            if open_ is None or open_[0] != name:
                raise ValueError(f"end marker of section {name!r} without its start marker")
            found[name] = (open_[1], m.end())
            open_ = None
    if open_ is not None:
        raise ValueError(f"section {open_[0]!r} has no end marker")
    return found


def outside(text: str) -> str:
    """What ``text`` holds outside its marked sections (for the check that nothing else is there)."""
    spans = sorted(sections(text).values())
    parts, at = [], 0
    for start, end in spans:
        parts.append(text[at:start])
        at = end
    parts.append(text[at:])
    return "".join(parts)


def command_of(heading: str) -> str | None:
    """The command a section's heading names: the spans in backticks of its closing parenthesis (of
    the whole heading where it has none), joined by ``": "``; None where it names none."""
    tail = re.search(r"\(([^()]*)\)\s*$", heading)
    spans = re.findall(r"`([^`]+)`", tail.group(1) if tail else heading) or re.findall(r"`([^`]+)`", heading)
    return ": ".join(spans) if spans else None


def with_provenance(text: str, command: str | None = None, taken: Mapping[str, str] | None = None) -> str:
    """``text`` with the :data:`PROVENANCE` lines it lacks inserted under its first heading: into the list
    that follows the heading (after the provenance lines it has, at its top where it has none), as a list
    of their own where no list follows; under the start marker where there is no heading."""
    lines = text.split("\n")
    present = {key for key in PROVENANCE if any(line.startswith(f"- {key}:") for line in lines)}
    if len(present) == len(PROVENANCE):
        return text
    head = next((i for i, line in enumerate(lines) if line.startswith("#")), None)
    if head is None:
        head = next((i for i, line in enumerate(lines) if MARKER.fullmatch(line.strip())), -1)
    else:
        command = command or command_of(lines[head])
    missing = [line for line in provenance(command or "unknown", taken) if line[2:].split(":", 1)[0] not in present]
    first = head + 1
    while first < len(lines) and not lines[first].strip():
        first += 1
    if first < len(lines) and lines[first].startswith("- "):
        at, i = first, first  # after the list's last provenance line, at its top where it has none
        while i < len(lines) and lines[i].startswith("- "):
            if lines[i][2:].split(":", 1)[0] in present:
                at = i + 1
            i += 1
        return "\n".join(lines[:at] + missing + lines[at:])
    return "\n".join(lines[: head + 1] + ["", *missing, ""] + lines[first:])


def write_section(
    path: Path, text: str, section: str, command: str | None = None, taken: Mapping[str, str] | None = None
) -> None:
    """Replace (or append) the marked section ``section`` of the benchmarks file with ``text``.

    ``text`` is the section, its markers included (added where it has none). The provenance lines it
    does not carry are inserted under its heading (:func:`with_provenance`): ``command`` is the command
    that measured it (None: the one its heading names in backticks); ``taken`` the :func:`stamp` of
    results measured earlier and rendered now (None: this process's, now). A file whose
    markers do not pair up raises ValueError and is left as it was."""
    if {m.group(1) for m in MARKER.finditer(text)} - {section}:
        raise ValueError(f"the text of section {section!r} holds markers of another section")
    start, end = f"<!-- bench:{section}:start -->", f"<!-- bench:{section}:end -->"
    body = text.strip("\n")
    if not body.startswith(start):
        body = f"{start}\n{body}"
    if not body.endswith(end):
        body = f"{body}\n\n{end}"
    sections(body)  # its own markers: once each, in order
    body = with_provenance(body, command, taken) + "\n"
    old = path.read_text() if path.exists() else HEADER
    spans = sections(old)
    if section in spans:
        a, b = spans[section]
        if old[b : b + 1] == "\n":
            b += 1
        new = old[:a] + body + old[b:]
    else:
        new = old.rstrip("\n") + "\n\n" + body
    path.write_text(new)
