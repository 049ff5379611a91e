"""The distribution's metadata: the licence as an SPDX expression with its text shipped (PEP 639; setuptools
stops accepting the ``license = {text = ...}`` table after 2027-02-18)."""

import importlib.metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_licence_is_an_spdx_expression_and_its_text_is_shipped() -> None:
    md = importlib.metadata.metadata("formation-onboard")
    assert md["License-Expression"] == "Apache-2.0"
    assert md.get_all("License-File") == ["LICENSE"]
    text = (ROOT / "LICENSE").read_text(encoding="utf-8")
    for line in ("Apache License", "Version 2.0, January 2004", "END OF TERMS AND CONDITIONS"):
        assert line in text, line
