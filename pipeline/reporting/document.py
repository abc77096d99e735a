"""The report as a document: sections of paragraphs, tables and lists, rendered as Markdown and as
one self-contained HTML page. Every table is built once (:class:`Table`) and rendered both
ways, so the two reports cannot disagree."""

from __future__ import annotations

import html
import os
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Table:
    header: list[str]
    rows: list[list[str]]
    caption: str = ""


@dataclass
class Section:
    title: str
    blocks: list = field(default_factory=list)  # str paragraphs, Table, ("ul", [items])

    def p(self, text: str) -> Section:
        self.blocks.append(text)
        return self

    def table(self, table: Table) -> Section:
        self.blocks.append(table)
        return self

    def ul(self, items: list[str]) -> Section:
        self.blocks.append(("ul", items))
        return self


def to_markdown(title: str, sections: list[Section]) -> str:
    def cell(text: str) -> str:
        return str(text).replace("|", "\\|").replace("\n", " ")

    lines = [f"# {title}", ""]
    for s in sections:
        lines += [f"## {s.title}", ""]
        for b in s.blocks:
            if isinstance(b, Table):
                if b.caption:
                    lines += [f"*{b.caption}*", ""]
                lines.append("| " + " | ".join(cell(h) for h in b.header) + " |")
                lines.append("|" + "|".join("---" for _ in b.header) + "|")
                lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in b.rows]
            elif isinstance(b, tuple):
                lines += [f"- {item}" for item in b[1]]
            else:
                lines.append(b)
            lines.append("")
    return "\n".join(lines)


def escape(text) -> str:
    """Any value as HTML text, quotes escaped too: it also goes into attributes."""
    return html.escape(str(text), quote=True)


def table_html(t: Table) -> str:
    out = ["<table>"]
    if t.caption:
        out.append(f"<caption>{escape(t.caption)}</caption>")
    out.append("<thead><tr>" + "".join(f"<th>{escape(h)}</th>" for h in t.header) + "</tr></thead><tbody>")
    out += ["<tr>" + "".join(f"<td>{escape(c)}</td>" for c in row) + "</tr>" for row in t.rows]
    out.append("</tbody></table>")
    return "\n".join(out)


def section_html(s: Section) -> str:
    out = [f"<h2>{escape(s.title)}</h2>"]
    for b in s.blocks:
        if isinstance(b, Table):
            out.append(table_html(b))
        elif isinstance(b, tuple):
            out.append("<ul>" + "".join(f"<li>{escape(i)}</li>" for i in b[1]) + "</ul>")
        else:
            out.append(f"<p>{escape(b)}</p>")
    return "\n".join(out)


def relative_src(path: Path, base: Path) -> str:
    """``path`` relative to the page's folder ``base``: the page and its images move together."""
    return Path(os.path.relpath(Path(path).resolve(), Path(base).resolve())).as_posix()


_CSS = """body{font-family:system-ui,sans-serif;max-width:1200px;margin:1em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:.8em 0;font-size:.85em}th,td{border:1px solid #bbb;padding:3px 7px;
text-align:right}th:first-child,td:first-child{text-align:left}caption{text-align:left;font-style:italic;
padding:2px 0}img.plot{max-width:100%;border:1px solid #ddd;margin:.4em 0}.gallery{display:flex;flex-wrap:wrap;
gap:8px}.gallery figure{margin:0;font-size:.75em;text-align:center}
.gallery img{image-rendering:pixelated;max-width:400px}.headline li{margin:.2em 0}"""


def render_html(title: str, headline_lines: list[str], sections: list[Section], figures: list[tuple[str, Path]],
                extra_html: list[str], base: Path, lead_html: list[str] = ()) -> str:
    """The page: headline, the first section, ``lead_html``, the plots, the other sections, ``extra_html``."""
    body = [f"<h1>{escape(title)}</h1>", '<ul class="headline">'
            + "".join(f"<li>{escape(line)}</li>" for line in headline_lines) + "</ul>"]
    body += [section_html(s) for s in sections[:1]]
    body += list(lead_html)
    if figures:
        body.append("<h2>Plots</h2>")
        for caption, path in figures:
            body.append(f'<figure><img class="plot" src="{escape(relative_src(path, base))}" alt="{escape(caption)}">'
                        f"<figcaption>{escape(caption)}</figcaption></figure>")
    body += [section_html(s) for s in sections[1:]]
    body += extra_html
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{escape(title)}</title><style>{_CSS}</style></head><body>\n" + "\n".join(body)
            + "\n</body></html>\n")
