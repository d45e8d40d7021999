"""``pbrfit demo``: the course's gallery rendered into a folder, with an ``index.html``.

Procedural scenes always; the course's real assets too when they are found
(``PBRFIT_ASSETS`` or ``../shared/assets``); the glTF models when the loader
can read them; and a short fit at the end. Every image is written as soon as
it is rendered; one that fails is reported on the page (and in the exit
status) without losing the others.

Display only: the path-traced pictures are denoised (``fitting.render.denoise_rendered``:
Intel Open Image Denoise guided by albedo and normal buffers), the picture as rendered is
kept in ``images/raw/``, and the short fit's targets and renders are never denoised.
"""
from __future__ import annotations

import html
import json
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Entry:
    section: str
    title: str
    preset: str
    options: dict = field(default_factory=dict)
    image: str | None = None
    seconds: float | None = None
    error: str | None = None
    #: The picture as rendered, before denoising (None where it was not denoised), and the two times.
    raw_image: str | None = None
    render_seconds: float | None = None
    denoise_seconds: float | None = None
    note: str | None = None


def _gallery(quick: bool):
    """(section, title, preset, options) for every picture; assets are paths or None when absent."""
    from scenes.assets import asset

    size = (128, 128) if quick else (256, 256)
    low = 4 if quick else 16
    mid = 8 if quick else 32
    items = [
        ("TP8 textures", "Textured quad, unlit (level 0)", "textured_quad", dict(lit=False, spp=low)),
        ("TP8 textures", "Textured quad, lit", "textured_quad", dict(lit=True, spp=low)),
        ("TP8 textures", "Bump mapping (level 1)", "bump", dict(spp=mid)),
        ("TP8 textures", "Normal mapping (level 1)", "normal_map", dict(spp=mid)),
        ("TP8 textures", "Procedural skybox (level 2)", "skybox", dict(spp=4)),
        ("TP8 textures", "Mirror sphere in the skybox (level 2)", "mirror", dict(spp=mid)),
        ("TP9 PBR", "Phong (level 0)", "phong", dict(spp=mid)),
        ("TP9 PBR", "Phong with an albedo map", "phong_albedo", dict(spp=mid)),
        ("TP9 PBR", "Phong with a metalness map", "phong_metalness", dict(spp=mid)),
        ("TP9 PBR", "Phong with a roughness (specular) map", "phong_roughness", dict(spp=mid)),
        ("TP9 PBR", "Phong with ambient occlusion (level 1)", "phong_ao", dict(spp=mid)),
        ("TP9 PBR", "Emission (level 1)", "emission", dict(spp=mid)),
        ("TP9 PBR", "glTF metallic-roughness spheres (level 2)", "pbr_spheres", dict(spp=mid, count=4 if quick else 5)),
    ]
    real = [
        ("Course assets", "Parrot texture on the quad", "textured_quad", dict(texture=asset("tp", "pic.png"), spp=low)),
        ("Course assets", "Course height map (bumpmap.png)", "bump", dict(height=asset("tp", "bumpmap.png"), spp=mid)),
        ("Course assets", "Brick normal map", "normal_map",
         dict(normals=asset("textures", "brique_norm.png"), texture=asset("textures", "brique.png"), spp=mid)),
        ("Course assets", "Lake skybox", "skybox", dict(skybox=asset("skybox_lake"), spp=4)),
        ("Course assets", "Woods skybox (ground, roof, sides)", "skybox", dict(skybox=asset("tp", "skybox_woods"), spp=4)),
        ("Course assets", "Parrot on all six faces", "skybox", dict(skybox=asset("tp", "pic.png"), spp=4)),
        ("Course assets", "Mirror sphere in the lake", "mirror", dict(skybox=asset("skybox_lake"), spp=mid)),
        ("Course assets", "Metalness map (metalnessmap.png)", "phong_metalness",
         dict(metalness=asset("tp", "metalnessmap.png"), spp=mid)),
        ("Course assets", "AO map (AOmap.png)", "phong_ao", dict(occlusion=asset("tp", "AOmap.png"), spp=mid)),
        ("Course assets", "Duck texture as albedo", "phong_albedo", dict(albedo=asset("tp", "DuckTexture.png"), spp=mid)),
        ("Course assets", "PBR spheres in the lake", "pbr_spheres",
         dict(skybox=asset("skybox_lake"), spp=mid, count=4 if quick else 5)),
    ]
    for section, title, name, options in real:
        if all(v is not None for v in options.values()):
            items.append((section, title, name, {k: str(v) if isinstance(v, Path) else v for k, v in options.items()}))
    return [(s, t, n, {**o, "size": size}) for s, t, n, o in items]


#: Presets whose pictures have no Monte Carlo noise to remove (the sky seen directly): left as rendered.
_NOT_DENOISED = ("skybox",)


def _gltf_gallery(quick: bool):
    """The course's glTF models, with their own materials and as mirrors, when the assets are present."""
    from scenes.assets import asset

    size = (128, 128) if quick else (256, 256)
    spp = 8 if quick else 32
    duck = asset("models", "Duck", "Duck.glb")
    bottle = asset("models", "WaterBottle", "WaterBottle.gltf")
    lake = asset("skybox_lake")
    items = []
    for title, path in (("Duck", duck), ("WaterBottle", bottle)):
        if path is None:
            continue
        items.append(("glTF models", f"{title}, its own PBR materials", "gltf",
                      dict(model=str(path), skybox=str(lake) if lake else None, size=size, spp=spp)))
        items.append(("glTF models", f"{title} as a mirror in the skybox", "mirror",
                      dict(mesh=str(path), skybox=str(lake) if lake else None, size=size, spp=spp)))
    return items


def _gltf_scene(model: str, skybox, size, spp) -> dict:
    from scenes.environments import model_in_skybox

    return model_in_skybox(model, skybox, size=size, spp=spp, normalize=True, auto_camera=True)


def run_demo(out_dir, quick: bool = False, fit: bool = True) -> Path:
    """Render the gallery into ``out_dir``; return the path of its ``index.html``."""
    from scenes import presets

    out = Path(out_dir)
    (out / "images" / "raw").mkdir(parents=True, exist_ok=True)
    entries: list[Entry] = []
    items = _gallery(quick) + _gltf_gallery(quick)
    started = time.perf_counter()
    for number, (section, title, name, options) in enumerate(items):
        entry = Entry(section, title, name, {k: v for k, v in options.items()})
        filename = f"images/{number:02d}_{name}.png"
        t0 = time.perf_counter()
        try:
            if name == "gltf":
                scene = _gltf_scene(options["model"], options.get("skybox"), options["size"], options["spp"])
            else:
                scene = presets.preset(name, **options)
            entry.image, entry.raw_image = _render_entry(out, filename, scene, name not in _NOT_DENOISED, entry)
        except Exception as exc:  # one broken picture must not lose the others
            entry.error = f"{exc.__class__.__name__}: {exc}"
            (out / "errors.log").open("a").write(f"{title}\n{traceback.format_exc()}\n")
        entry.seconds = round(time.perf_counter() - t0, 2)
        entries.append(entry)
        print(f"[{time.perf_counter() - started:6.1f} s] {title}: "
              f"{'ok' if entry.error is None else 'FAILED: ' + entry.error.splitlines()[0]} ({entry.seconds:.1f} s)")
        _write_index(out, entries, None)

    fit_section = None
    if fit:
        t0 = time.perf_counter()
        try:
            from . import demo_fit

            fit_section = demo_fit(out / "fit")
            fit_section["seconds"] = round(time.perf_counter() - t0, 1)
        except Exception as exc:
            fit_section = {"title": "Short fit", "error": f"{exc.__class__.__name__}: {exc}", "images": []}
            (out / "errors.log").open("a").write(f"fit\n{traceback.format_exc()}\n")
        print(f"[{time.perf_counter() - started:6.1f} s] short fit: {'FAILED: ' + fit_section['error'] if 'error' in fit_section else 'ok'}")
    index = _write_index(out, entries, fit_section)
    failures = [e for e in entries if e.error] + ([fit_section] if fit_section and "error" in fit_section else [])
    if failures:
        raise RuntimeError(f"{len(failures)} demo item(s) failed; see {out / 'errors.log'} and {index}")
    return index


def _render_entry(out: Path, filename: str, scene, denoise: bool, entry: Entry):
    """Render one picture (denoised for display where ``denoise``, the raw one kept beside it); (image, raw)."""
    from scenes.images import write_image

    from .render import DenoiseError, denoise_rendered, load_scene, render

    t0 = time.perf_counter()
    scene = load_scene(scene)
    image = render(scene, progress=False)  # the demo prints a line per picture instead
    entry.render_seconds = round(time.perf_counter() - t0, 2)
    if not denoise:
        write_image(out / filename, image)
        return filename, None
    raw = f"images/raw/{Path(filename).name}"
    write_image(out / raw, image)
    t1 = time.perf_counter()
    try:
        clean = denoise_rendered(scene, image)
    except DenoiseError as exc:  # no denoiser here: the picture as rendered still makes the gallery
        entry.note = f"not denoised: {exc}"
        write_image(out / filename, image)
        return filename, None
    entry.denoise_seconds = round(time.perf_counter() - t1, 2)
    write_image(out / filename, clean)
    return filename, raw


def _format_options(options: dict) -> str:
    parts = []
    for key, value in options.items():
        if value is None:
            continue
        if isinstance(value, str) and ("/" in value or "\\" in value):
            value = Path(value).name or value
        parts.append(f"{key}={value}")
    return ", ".join(parts)


def _timing(e: Entry) -> str:
    """'2.1 s (render 1.9 s + denoise 0.2 s, as rendered: images/raw/...)' for a figure's caption."""
    if e.seconds is None:
        return "? s"
    if e.denoise_seconds is None:
        return f"{e.seconds} s" + (f"; {e.note}" if e.note else "")
    return f"{e.seconds} s (render {e.render_seconds} s + denoise {e.denoise_seconds} s; as rendered: {e.raw_image})"


def _write_index(out: Path, entries: list[Entry], fit_section: dict | None) -> Path:
    sections: dict[str, list[Entry]] = {}
    for entry in entries:
        sections.setdefault(entry.section, []).append(entry)
    body = []
    for section, items in sections.items():
        body.append(f"<h2>{html.escape(section)}</h2><div class='grid'>")
        for e in items:
            picture = (f"<img src='{html.escape(e.image)}' alt='{html.escape(e.title)}'>" if e.image
                       else f"<div class='error'>{html.escape(e.error or 'not rendered')}</div>")
            body.append(f"<figure>{picture}<figcaption><b>{html.escape(e.title)}</b><br>"
                        f"<code>{html.escape(e.preset)}</code> {html.escape(_format_options(e.options))}"
                        f"<br><small>{html.escape(_timing(e))}</small></figcaption></figure>")
        body.append("</div>")
    if fit_section:
        body.append(f"<h2>{html.escape(fit_section.get('title', 'Short fit'))}</h2>")
        if "error" in fit_section:
            body.append(f"<div class='error'>{html.escape(fit_section['error'])}</div>")
        if fit_section.get("page"):
            page_link = html.escape(f"fit/{fit_section['page']}")
            body.append(f"<p>The fit's own page: <a href='{page_link}'>{page_link}</a></p>")
        body.append("<div class='grid'>")
        for image in fit_section.get("images", []):
            body.append(f"<figure><img src='fit/{html.escape(image)}'><figcaption>{html.escape(image)}</figcaption></figure>")
        body.append("</div>")
        figures = fit_section.get("figures")
        if figures:
            body.append(f"<pre>{html.escape(json.dumps(figures, indent=2))}</pre>")
    page = f"""<!doctype html><html><head><meta charset='utf-8'><title>pbrfit demo</title>
<style>body{{font-family:sans-serif;margin:2em;background:#fafafa}} .grid{{display:flex;flex-wrap:wrap;gap:1em}}
figure{{margin:0;width:260px}} img{{width:256px;image-rendering:pixelated;border:1px solid #ccc}}
figcaption{{font-size:13px}} .error{{width:256px;height:120px;background:#fee;color:#900;font-size:12px;overflow:auto}}</style>
</head><body><h1>pbrfit demo</h1><p>The course's scenes (HAI719I labs "Textures" and "PBR rendering"),
rendered physically based with Mitsuba 3 (<code>llvm_ad_rgb</code>). PNGs are tonemapped sRGB. Path-traced pictures
are denoised for display (Intel Open Image Denoise, guided by albedo and normals); each one as rendered is in
<code>images/raw/</code>. Nothing a fit measures is ever denoised.</p>
{''.join(body)}</body></html>"""
    index = out / "index.html"
    index.write_text(page)
    (out / "gallery.json").write_text(json.dumps([e.__dict__ for e in entries] + ([fit_section] if fit_section else []),
                                                 indent=2, default=str))
    return index
