"""The operator's page (issue 16): a read-only web page over the services' REST APIs.

``app.py`` serves the page (``static/``) and a small JSON API the page reads (``/api/…``);
``views.py`` turns what the services answer into what the page shows; the server-side
min/max bucketing of long histories is ``shared/downsample.py`` (the datastore's trend log
buckets with it too).
"""

UPLOT_VERSION = "1.6.32"
"""The vendored charting library (``static/vendor/``, MIT)."""
