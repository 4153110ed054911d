"""The live viewer (``/viewer``): per-frame events of the ``Track`` sessions on Redis
(:mod:`.publisher` writes them, :mod:`.events` names and reads them), the virtual
view (:mod:`.render`), the login cookie (:mod:`.auth`), the server-sent event
stream of one session (:mod:`.stream`) and the page (``static/``)."""
