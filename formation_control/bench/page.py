"""Write a ``formation-bench --json`` result into the performance page's table.

    python -m formation_control.bench.page BENCH_JSON [PAGE]

replaces everything between ``<!-- bench-table:begin -->`` and ``<!-- bench-table:end -->`` in
PAGE (default ``doc/performance.md``) with one line saying which run it is (duration, load
average, CPUs, Python) and the rows as ``formation-bench`` prints them, so the page's table is
always a run's output, never edited by hand. The rest of the page is left byte for byte.
Exit codes: 0 written; 2 a file is missing, unreadable, not a bench result, or the page has no
markers (one line on stderr naming the file).
"""

import json
import sys
from typing import Optional, Sequence

from formation_control.bench.rows import format_table

BEGIN = '<!-- bench-table:begin -->'
END = '<!-- bench-table:end -->'
DEFAULT_PAGE = 'doc/performance.md'


class PageError(ValueError):
    """A bench result or page that cannot be used; the message names the file and the reason."""


def table_block(result: dict) -> str:
    """Return the Markdown put between the markers for one bench result.

    Args:
        result: the JSON object ``formation-bench --json`` writes (``rows``, ``seconds`` in s,
            ``load_average`` as os.getloadavg(), ``cpus``, ``python``, ``failed`` groups).

    Returns:
        The provenance line, a blank line and the table, each line ending in a newline.
    """
    load = result.get('load_average') or [float('nan')]
    options, skip = [], False
    for item in result.get('command', [])[1:]:   # the command line without its --json FILE
        if skip or item.startswith('--json='):
            skip = False
        elif item == '--json':
            skip = True
        else:
            options.append(item)
    line = f"`formation-bench {' '.join(options)}`: " if options else \
        '`formation-bench`, all rows: '
    line += (f"{result.get('seconds', float('nan')):.0f} s, load average {load[0]:.1f} at the "
             f"end on {result.get('cpus', '?')} CPUs, Python {result.get('python', '?')}.")
    if result.get('failed'):
        line += f" Groups that failed: {', '.join(result['failed'])}."
    return f'{line}\n\n{format_table(result["rows"])}\n'


def replace_table(page_text: str, block: str) -> str:
    """Return ``page_text`` with the text between the markers replaced by ``block``.

    Args:
        page_text: the Markdown page.
        block: the new table block (:func:`table_block`).

    Raises:
        PageError: the page lacks a marker, or has them in the wrong order.
    """
    start = page_text.find(BEGIN)
    end = page_text.find(END)
    if start < 0 or end < 0 or end < start:
        raise PageError(f'no {BEGIN} ... {END} pair')
    head = page_text[:start + len(BEGIN)]
    return f'{head}\n{block}{page_text[end:]}'


def update_page(bench_json: str, page: str = DEFAULT_PAGE) -> None:
    """Rewrite ``page``'s bench table from the result file ``bench_json``.

    Args:
        bench_json: ``formation-bench --json`` output.
        page: the Markdown page to rewrite.

    Raises:
        PageError: a file is missing or unreadable, the JSON holds no ``rows`` list, or the
            page has no markers; the message names the file.
    """
    try:
        with open(bench_json, encoding='utf-8') as f:
            result = json.load(f)
    except (OSError, ValueError) as exc:
        raise PageError(f'{bench_json}: {exc}') from None
    if not isinstance(result, dict) or not isinstance(result.get('rows'), list):
        raise PageError(f'{bench_json}: not a formation-bench result (no "rows" list)')
    try:
        with open(page, encoding='utf-8') as f:
            text = f.read()
    except OSError as exc:
        raise PageError(f'{page}: {exc}') from None
    try:
        new = replace_table(text, table_block(result))
    except PageError as exc:
        raise PageError(f'{page}: {exc}') from None
    except (KeyError, TypeError) as exc:
        raise PageError(f'{bench_json}: a row lacks a field ({exc})') from None
    with open(page, 'w', encoding='utf-8') as f:
        f.write(new)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the command line; return the exit code."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) not in (1, 2) or args[0].startswith('-'):
        print('usage: python -m formation_control.bench.page BENCH_JSON [PAGE]', file=sys.stderr)
        return 2
    try:
        update_page(*args)
    except PageError as exc:
        print(f'bench_page: error: {exc}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
