"""The relighting renderer (design §10-13): one frame of a built store from a new camera, under
new lights, optionally deformed.

    from srf.render import Renderer, RenderOptions
    frame = Renderer(store, RenderOptions(lookup="rotation")).render(camera, lights)

Modules, in the order a frame uses them: :mod:`~srf.render.options` (the options and their
defaults), :mod:`~srf.render.renderer` (composition), :mod:`~srf.render.lookup` (the look-up
function L), :mod:`~srf.render.ulr` (camera and light weights), :mod:`~srf.render.lights` and
:mod:`~srf.render.envmap` (new lights), :mod:`~srf.render.ops` (shading operations),
:mod:`~srf.render.source`, :mod:`~srf.render.cache` and :mod:`~srf.render.execute` (deferred
execution against the chunk cache), :mod:`~srf.render.splat` (EWA splatting).
"""

__all__ = ["Renderer", "RenderOptions", "Frame"]


def __getattr__(name: str):
    # lazy: importing srf.render.options (the CLI's defaults) must not load the whole renderer
    if name == "RenderOptions":
        from srf.render.options import RenderOptions

        return RenderOptions
    if name in ("Renderer", "Frame"):
        from srf.render import renderer

        return getattr(renderer, name)
    raise AttributeError(f"module 'srf.render' has no attribute {name!r}")
