"""The report's tiny document model, rendered to both Markdown (``report.md``) and HTML (``report.html``)."""

from __future__ import annotations

import base64
import html
import math
import re
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Doc:
    blocks: list[tuple[str, Any]] = field(default_factory=list)

    def h(self, level: int, text: str) -> None:
        self.blocks.append(("h", (level, text)))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def bullets(self, items: list[str]) -> None:
        if items:
            self.blocks.append(("ul", items))

    def table(self, header: list[str], rows: list[list[Any]]) -> None:
        self.blocks.append(("table", (header, rows)))

    def figure(self, rel_path: str, png: bytes, caption: str) -> None:
        self.blocks.append(("fig", (rel_path, png, caption)))

    def gallery(self, items: list[tuple[str, str]], caption: str) -> None:
        """Linked images: (path relative to the run folder, alt text)."""
        if items:
            self.blocks.append(("gallery", (items, caption)))

    def sheet(self, rel_path: str, caption: str) -> None:
        """One large linked image (the contact sheet)."""
        self.blocks.append(("sheet", (rel_path, caption)))

    def viewer(self, model_src: str, script_rel: str, link_rel: str, caption: str) -> None:
        """An interactive 3D view (the vendored ``<model-viewer>``) of a GLB; Markdown gets the link.

        ``model_src``: the GLB as a data URI (so ``file://`` pages need no fetch permission) or a
        relative path; ``script_rel``: the viewer script relative to the report.
        """
        self.blocks.append(("viewer", (model_src, script_rel, link_rel, caption)))

    def markdown(self) -> str:
        out: list[str] = []
        for kind, v in self.blocks:
            if kind == "h":
                out.append("#" * v[0] + " " + v[1])
            elif kind == "p":
                out.append(v)
            elif kind == "ul":
                out.append("\n".join(f"- {x}" for x in v))
            elif kind == "table":
                header, rows = v

                def md(c: Any) -> str:
                    return _cell(c).replace("|", "\\|").replace("\n", " ")

                out.append(
                    "| "
                    + " | ".join(md(h) for h in header)
                    + " |\n|"
                    + "---|" * len(header)
                    + "\n"
                    + "\n".join("| " + " | ".join(md(c) for c in r) + " |" for r in rows)
                )
            elif kind == "fig":
                out.append(f"![{v[2]}]({v[0]})\n\n*{v[2]}*")
            elif kind == "sheet":
                out.append(f"[![{v[1]}]({v[0]})]({v[0]})\n\n*{v[1]}*")
            elif kind == "viewer":
                out.append(f"[3D view: {v[2]}]({v[2]})\n\n*{v[3]}*")
            elif kind == "gallery":
                items, caption = v
                out.append(f"*{caption}*\n\n" + " ".join(f"[![{alt}]({p})]({p})" for p, alt in items))
        return "\n\n".join(out) + "\n"

    def html(self, title: str) -> str:
        e = html.escape
        body: list[str] = []
        for kind, v in self.blocks:
            if kind == "h":
                body.append(f"<h{v[0]}>{e(v[1])}</h{v[0]}>")
            elif kind == "p":
                body.append(f"<p>{_inline(v)}</p>")
            elif kind == "ul":
                body.append("<ul>" + "".join(f"<li>{_inline(x)}</li>" for x in v) + "</ul>")
            elif kind == "table":
                header, rows = v
                body.append(
                    "<table><thead><tr>"
                    + "".join(f"<th>{e(h)}</th>" for h in header)
                    + "</tr></thead><tbody>"
                    + "".join("<tr>" + "".join(f"<td>{e(_cell(c))}</td>" for c in r) + "</tr>" for r in rows)
                    + "</tbody></table>"
                )
            elif kind == "fig":
                b64 = base64.b64encode(v[1]).decode()
                body.append(
                    f'<figure><img class="plot" alt="{e(v[2])}" src="data:image/png;base64,{b64}">'
                    f"<figcaption>{e(v[2])}</figcaption></figure>"
                )
            elif kind == "sheet":
                body.append(
                    f'<figure><a href="{e(v[0])}"><img class="sheet" alt="{e(v[1])}" src="{e(v[0])}"></a>'
                    f"<figcaption>{e(v[1])}</figcaption></figure>"
                )
            elif kind == "viewer":
                body.append(_viewer_html(*v))
            elif kind == "gallery":
                items, caption = v
                body.append(
                    '<figure><div class="gallery">'
                    + "".join(
                        f'<a href="{e(p)}"><img class="overlay" loading="eager" alt="{e(alt)}" src="{e(p)}"></a>'
                        for p, alt in items
                    )
                    + f"</div><figcaption>{e(caption)}</figcaption></figure>"
                )
        # The check writes how many images decoded into the page (the browser test reads it).
        check = (
            "<script>window.addEventListener('load',function(){var im=document.images,n=0;"
            "for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)n++;}"
            "var d=document.getElementById('image-check');d.setAttribute('data-loaded',n);"
            "d.setAttribute('data-total',im.length);d.textContent=n+' of '+im.length+' images loaded';});"
            "</script>"
        )
        return (
            f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{e(title)}</title>'
            f"<style>{_CSS}</style></head><body>\n"
            + "\n".join(body)
            + '\n<footer><span id="image-check" data-loaded="-1" data-total="-1">images not checked</span></footer>'
            + check
            + "\n</body></html>\n"
        )


def _viewer_html(model_src: str, script_rel: str, link_rel: str, caption: str) -> str:
    """The viewer and its check: ``#viewer-check`` gets data-state (pending|loaded|error|no-viewer) and
    data-errors (console errors, uncaught exceptions and rejections counted on the page), which the
    browser test reads."""
    e = html.escape
    hook = (
        "<script>(function(){var c=document.getElementById('viewer-check'),n=0;"
        "function bad(m){n++;c.setAttribute('data-errors',n);c.setAttribute('data-last-error',String(m).slice(0,300));}"
        "window.__viewerBad=bad;var ce=console.error;console.error=function(){"
        "bad(Array.prototype.join.call(arguments,' '));return ce.apply(console,arguments);};"
        "window.addEventListener('error',function(ev){bad(ev.message||'error');});"
        "window.addEventListener('unhandledrejection',function(ev){bad(ev.reason);});})();</script>"
    )
    watch = (
        "<script>(function(){var c=document.getElementById('viewer-check'),"
        "mv=document.getElementById('progress-viewer');"
        "if(!window.customElements||!customElements.get('model-viewer')){c.setAttribute('data-state','no-viewer');"
        "c.textContent='3D viewer script did not load';return;}"
        "mv.addEventListener('load',function(){c.setAttribute('data-state','loaded');c.textContent='3D model loaded';});"
        "mv.addEventListener('error',function(ev){c.setAttribute('data-state','error');"
        "c.textContent='3D model failed to load';window.__viewerBad('model-viewer: '+"
        "JSON.stringify(ev.detail&&ev.detail.type));});})();</script>"
    )
    return (
        '<figure><span id="viewer-check" data-state="pending" data-errors="0">3D model pending</span>'
        + hook
        + f'<script src="{e(script_rel)}"></script>'
        + f'<model-viewer id="progress-viewer" src="{e(model_src)}" alt="{e(caption)}" loading="eager" camera-controls '
        'camera-orbit="45deg 60deg auto" shadow-intensity="0" exposure="1.1" '
        'style="width:100%;height:560px;background:#f6f8fa"></model-viewer>'
        + watch
        + f'<figcaption>{e(caption)} (<a href="{e(link_rel)}">{e(link_rel)}</a>)</figcaption></figure>'
    )


_CSS = """
body{font-family:system-ui,-apple-system,'DejaVu Sans',sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;
color:#1d232a;line-height:1.45}
h1{border-bottom:2px solid #006eff}h2{margin-top:1.8em;border-bottom:1px solid #d0d7de}
table{border-collapse:collapse;margin:0.6em 0;font-size:0.92em}
th,td{border:1px solid #d0d7de;padding:3px 8px;text-align:right}th{background:#f1f4f8}
td:first-child,th:first-child{text-align:left}
img.plot{max-width:100%}figure{margin:1em 0}figcaption{color:#57606a;font-size:0.9em}
.gallery{display:flex;flex-wrap:wrap;gap:6px}.gallery img{width:280px;height:auto;border:1px solid #d0d7de}
img.sheet{max-width:100%}code{background:#f1f4f8;padding:0 3px}footer{color:#57606a;margin-top:2em;font-size:0.85em}
"""


def _cell(c: Any) -> str:
    if c is None:
        return "-"
    if isinstance(c, float):
        if not math.isfinite(c):
            return "-"
        return f"{c:.3g}" if abs(c) >= 1e4 or (abs(c) < 1e-2 and c != 0) else f"{c:.2f}"
    return str(c)


_LINK = re.compile(r"\[([^\]]+)\]\(([^)\s]+)\)")


def _inline(text: str) -> str:
    """Markdown `code` spans and [text](relative links) to HTML; everything else escaped."""
    parts = html.escape(text, quote=False).split("`")
    out = "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))
    return _LINK.sub(lambda m: f'<a href="{html.escape(m.group(2))}">{m.group(1)}</a>', out)
