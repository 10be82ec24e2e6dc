"""Protocols are data from anyone: they may not write outside the working folder, list unbounded spots or
carry control characters in names; each refusal is one ProtocolFileError line naming the key."""

import pytest

from nlos_lab.acquisition.protocols import MAX_EXPLICIT_SPOTS, load_protocol, parse_protocol
from nlos_lab.errors import ProtocolFileError

BASE = '''name = "t"
[scan]
pattern = "lines"
positions = 4
'''


def _refused(text, match):
    with pytest.raises(ProtocolFileError, match=match) as err:
        parse_protocol(text)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("path", ["/tmp/scan.h5", "../scan.h5", "data/../../scan.h5", "~/scan.h5", "C:\\\\scan.h5",
                                  "..\\\\scan.h5"])
def test_output_paths_outside_the_working_folder_are_refused(path):
    _refused(BASE + f'[output]\npath = "{path}"\n', "working folder")


@pytest.mark.parametrize("path", ["scan.h5", "runs/day1/scan.h5", "./scan.h5"])
def test_relative_output_paths_inside_the_working_folder_are_kept(path):
    assert parse_protocol(BASE + f'[output]\npath = "{path}"\n').output == path


@pytest.mark.parametrize("text, match", [
    ('name = "a\\u0000b"\n[scan]\npattern = "lines"\n', "control character"),
    ('name = "a\\u001bb"\n[scan]\npattern = "lines"\n', "control character"),
    (BASE + '[output]\npath = "sc\\u0000an.h5"\n', "control character"),
    (BASE + '[simulation]\nscene = "pa\\ntch"\n', "control character"),
    ('name = ""\n[scan]\npattern = "lines"\n', "name is empty"),
])
def test_control_characters_in_names_are_refused(text, match):
    _refused(text, match)


def test_a_description_may_span_lines_but_hold_no_nul():
    assert parse_protocol('description = """two\nlines"""\n' + BASE).description == "two\nlines"
    _refused('description = "a\\u0000"\n' + BASE, "control character")


def test_explicit_spot_lists_are_capped():
    rows = ", ".join(["[0.0, 0.05]"] * (MAX_EXPLICIT_SPOTS + 1))
    _refused(f'name = "t"\n[scan]\npattern = "explicit"\nspots_m = [{rows}]\n', "at most")
    rows = ", ".join(["[0.0, 0.05]"] * 3)
    assert parse_protocol(f'name = "t"\n[scan]\npattern = "explicit"\nspots_m = [{rows}]\n').n_positions == 3


def test_a_protocol_file_name_with_a_nul_byte_is_one_line():
    with pytest.raises(ProtocolFileError, match="control character"):
        load_protocol("paper\x00.toml")
