"""JSON text from untrusted sources, before ``json.loads``: a nesting check that does not recurse.

``json.loads`` recurses once per nesting level and raises RecursionError far below any sensible size cap;
this scan counts brackets outside strings, iteratively. Used by ``python -m firmware_protocol encode`` and by
``onboard-ctl status`` (a robot's status JSON). Standard library only, like the rest of the package.
"""

from __future__ import annotations


def depth_within(text: str, max_depth: int) -> bool:
    """Whether the brackets of ``text`` nest at most ``max_depth`` deep (brackets inside strings skipped)."""
    depth = 0
    in_string = escaped = False
    for c in text:
        if in_string:
            if escaped:
                escaped = False
            elif c == "\\":
                escaped = True
            elif c == '"':
                in_string = False
        elif c == '"':
            in_string = True
        elif c in "[{":
            depth += 1
            if depth > max_depth:
                return False
        elif c in "]}":
            depth -= 1
    return True
