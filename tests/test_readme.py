"""The README's generated parts match what generates them (so the README stays true when a schema changes)."""

from __future__ import annotations

from dds_model.config import sensor_key_table
from tests.conftest import ROOT

BEGIN, END = "<!-- sensor-keys:", "<!-- sensor-keys: end -->"
REGENERATE = "python -c 'from dds_model.config import sensor_key_table; print(*sensor_key_table(), sep=chr(10))'"


def test_the_readme_sensor_key_table_is_the_schema_s():
    text = (ROOT / "README.md").read_text()
    start = text.index(BEGIN)
    body = text[text.index("\n", start) + 1 : text.index(END)].strip().splitlines()
    assert body == sensor_key_table(), f"README's sensor key table is out of date; regenerate it with {REGENERATE}"
