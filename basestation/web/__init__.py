"""The live web view of the fleet (``pfleet base --web``, ``pfleet view``); docs/webview.md.

* :mod:`basestation.web.picture`: pure; what the page needs beyond the
  :class:`basestation.monitor.Monitor` (trails, clouds, bearings, link rates) and the
  JSON snapshot the page draws;
* :mod:`basestation.web.control`: pure; who may command, and control requests ->
  link specs / vehicle commands;
* :mod:`basestation.web.server`: the aiohttp server in its own thread and event loop;
* :mod:`basestation.web.hook`: the few calls the base station's loop makes.
"""
