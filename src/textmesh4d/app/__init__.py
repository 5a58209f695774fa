"""``textmesh4d app``: a local web page (Gradio) to generate, watch, play and keep runs.

Modules, one concern each: :mod:`~textmesh4d.app.config` (AppConfig),
:mod:`~textmesh4d.app.jobs` (the queue; each run in a worker process),
:mod:`~textmesh4d.app.submit` (page inputs → checked, queued jobs),
:mod:`~textmesh4d.app.runs` (reading run directories: status, progress, previews, results),
:mod:`~textmesh4d.app.viewer` (the three.js viewer under ``/viewer/<run>/``),
:mod:`~textmesh4d.app.page` (the Gradio page), :mod:`~textmesh4d.app.server` (start, stop)
and :mod:`~textmesh4d.app.cli` (the command). Gradio is the optional extra ``app``
(``pip install 'textmesh4d[app]'``); nothing here imports it until the page is built.
"""

from textmesh4d.app.config import AppConfig

__all__ = ["AppConfig"]
