"""What a spreadsheet evaluates in a CSV: OWASP's rule, written out here apart from qtsd's own code.

OWASP, "CSV Injection" (owasp.org/www-community/attacks/CSV_Injection; the page's source is
pages/attacks/CSV_Injection.md in github.com/OWASP/www-community): "ensure that no cells begin with
any of the following characters: Equals to (=), Plus (+), Minus (-), At (@), Tab (0x09), Carriage
return (0x0D), Line feed (0x0A), Full-width (double-byte) variants of formula-initiating characters
such as ＝, ＋, －, and ＠". OWASP ASVS 5.0, requirement 1.2.10, adds the null character (0x00).
The page also warns that a field separator (',' or ';') can start a new cell in the middle of a
text, so the files are read with ',', ';' and a tab as the separator.

A cell that begins with '-' or '+' and is a plain number (sign, digits, one '.', an exponent) is
read by a spreadsheet as that number, not as a formula.
"""

from __future__ import annotations

import csv
import io
import re
import subprocess
from pathlib import Path

OWASP_TRIGGERS = ["=", "+", "-", "@", "\x09", "\x0d", "\x0a", "\uff1d", "\uff0b", "\uff0d", "\uff20"]
ASVS_TRIGGERS = ["\x00"]
TRIGGERS = OWASP_TRIGGERS + ASVS_TRIGGERS
PLAIN_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")
_NUL = "\ue000"  # the csv module refuses NUL (3.11): read as a private-use stand-in, still a trigger

# Hostile strings: each trigger, the two of the red team's report, OWASP's two examples, and triggers
# behind a separator or a line break in the middle of a text.
HOSTILE = [f"{t}HYPERLINK(\"http://127.0.0.1:1/x?\"&A1,\"open\")" for t in TRIGGERS] + [
    '=HYPERLINK("http://127.0.0.1:1/x?"&A1,"open")',
    '@SUM(1+1)*cmd|"/C calc"!A0',
    '=1+2";=1+2',
    "=1+2'\" ;,=1+2",
    "a;=1+1", "a,=1+1", "a\t=1+1", "a\n=1+1", "a\r\n@SUM(1)", 'a";-2+3', "a;\uff1d1+1",
    'a;"=1+1', 'a\n"=1+1', "-1e5", "-0.5", "-inf", "- 1",
]


def evaluated_cells(path: Path) -> list[tuple[str, int, str]]:
    """(separator, line, cell) of every cell a spreadsheet would take as a formula; [] if none."""
    with open(path, encoding="utf-8", newline="") as f:
        text = f.read().replace("\x00", _NUL)
    found = []
    for sep in (",", ";", "\t"):
        for line, row in enumerate(csv.reader(io.StringIO(text, newline=""), delimiter=sep), start=1):
            for cell in row:
                if cell[:1] in TRIGGERS + [_NUL] and not PLAIN_NUMBER.fullmatch(cell):
                    found.append((sep, line, cell))
    return found


def libreoffice_formulas(path: Path, profile: Path, separators: str = ",;\t") -> dict[str, list[str]]:
    """A real spreadsheet's word: LibreOffice Calc (Debian's libreoffice-calc-nogui) opens the CSV with
    each of ``separators`` (',', ';' and a tab unless told) as the separator and saves it as flat ODF;
    {separator: the formulas it found}. Each separator is a start of Calc of its own (2-3 s).

    The import filter's options are the tokens of the CSV filter (OpenOffice Developer's Guide,
    "Spreadsheets / Filter Options"): the separator as a character code, '"' (34) as the text
    delimiter, character set 76 (UTF-8), from line 1. A cell that holds a formula is saved with a
    table:formula attribute (OpenDocument 1.2, part 1, "table:formula"). Calc evaluates only a
    leading '=' on import; Excel's '+ - @' are left to evaluated_cells.
    """
    import shutil
    import xml.etree.ElementTree as ET

    soffice = shutil.which("soffice")
    found = {}
    for sep in separators:
        out = profile / f"out-{ord(sep)}"
        out.mkdir(parents=True, exist_ok=True)
        done = subprocess.run([soffice, f"-env:UserInstallation={(profile / 'user').as_uri()}", "--headless",
                               f"--infilter=CSV:{ord(sep)},34,76,1", "--convert-to", "fods", "--outdir", str(out),
                               str(path)], capture_output=True, text=True, timeout=180)
        fods = out / (path.stem + ".fods")
        assert done.returncode == 0 and fods.exists(), done.stderr
        formula = "{urn:oasis:names:tc:opendocument:xmlns:table:1.0}formula"
        found[sep] = [c.get(formula) for c in ET.parse(fods).iter() if c.get(formula) is not None]
    return found
