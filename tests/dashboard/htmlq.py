"""A tiny HTML query helper on the standard library, for tests that read pages without a browser.

``Page(html).find(tag="dd", data_stat="experts")`` returns the elements whose
attributes match (``data_stat`` spells ``data-stat``), each with its attributes
and its text content.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from html.parser import HTMLParser

VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "track", "wbr"}


@dataclass
class Element:
    tag: str
    attrs: dict[str, str]
    parts: list[str] = field(default_factory=list)
    parent: Element | None = None

    @property
    def text(self) -> str:
        return " ".join("".join(self.parts).split())

    def __getitem__(self, key: str) -> str:
        return self.attrs[key]

    def get(self, key: str, default: str | None = None) -> str | None:
        return self.attrs.get(key, default)

    def within(self, other: Element) -> bool:
        node = self.parent
        while node is not None:
            if node is other:
                return True
            node = node.parent
        return False


class _Parser(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.elements: list[Element] = []
        self.stack: list[Element] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        el = Element(
            tag, {k: (v if v is not None else "") for k, v in attrs}, parent=self.stack[-1] if self.stack else None
        )
        self.elements.append(el)
        if tag not in VOID:
            self.stack.append(el)

    def handle_startendtag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        el = Element(
            tag, {k: (v if v is not None else "") for k, v in attrs}, parent=self.stack[-1] if self.stack else None
        )
        self.elements.append(el)

    def handle_endtag(self, tag: str) -> None:
        for i in range(len(self.stack) - 1, -1, -1):
            if self.stack[i].tag == tag:
                del self.stack[i:]
                return

    def handle_data(self, data: str) -> None:
        for el in self.stack:
            el.parts.append(data)


class Page:
    def __init__(self, html: str) -> None:
        p = _Parser()
        p.feed(html)
        p.close()
        self.elements = p.elements

    def find(self, tag: str | None = None, *, within: Element | None = None, **attrs: str | bool) -> list[Element]:
        out = []
        for el in self.elements:
            if tag is not None and el.tag != tag:
                continue
            if within is not None and not el.within(within):
                continue
            ok = True
            for key, want in attrs.items():
                name = key.replace("_", "-")
                if want is True:
                    ok = name in el.attrs
                elif want is False:
                    ok = name not in el.attrs
                else:
                    ok = el.attrs.get(name) == want
                if not ok:
                    break
            if ok:
                out.append(el)
        return out

    def one(self, tag: str | None = None, **attrs: str | bool) -> Element:
        found = self.find(tag, **attrs)
        assert len(found) == 1, f"expected one <{tag} {attrs}>, found {len(found)}"
        return found[0]
