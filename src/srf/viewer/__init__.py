"""`srf view`: an interactive viewer in the browser (docs/viewer.md).

:mod:`srf.viewer.session` holds the scene being staged (a scene-file document and the time),
:mod:`srf.viewer.frames` schedules frames off the UI thread (newest request wins, previews while
dragging), :mod:`srf.viewer.app` is the viser page and its panels.
"""

from srf.viewer.session import Session, default_doc, doc_from_scene_file

__all__ = ["Session", "default_doc", "doc_from_scene_file", "serve"]


def serve(*args, **kwargs):
    """Start the viewer (:class:`srf.viewer.app.Viewer`); viser is imported only here."""
    from srf.viewer.app import Viewer

    return Viewer(*args, **kwargs)
