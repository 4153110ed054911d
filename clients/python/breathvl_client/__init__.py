"""BREATH-VL navigator client: the ``breathvl-client`` command and its pieces.

* :mod:`breathvl_client.grpc_track` streams a video through the gateway's ``Track``
  stream (paced at the video's frame rate, or as fast as the gateway takes frames);
* :mod:`breathvl_client.results` turns the stream's answers into a result folder
  (``poses.tum``, ``frames.jsonl``, ``track.json``) as the library's
  ``breathvl track`` writes it;
* :mod:`breathvl_client.rest` talks to the REST API (patients' airway maps, QA jobs);
* :mod:`breathvl_client.connection` resolves the gateway addresses, the API token
  and TLS;
* :mod:`breathvl_client.scope`, :mod:`~breathvl_client.video` and
  :mod:`~breathvl_client.recording` read a case's camera.json, its video and a
  fetched recording;
* :mod:`breathvl_client.commands` does what each command says;
  :mod:`breathvl_client.cli` parses the command line, nothing else.

The client installs alone: of this repository it imports only the wire package
(``breathvl_wire``, protos/python), never the ``breathvl`` library.

Units and frames are the wire contract's (``protos/breathvl/v1/common.proto``):
millimetres, seconds, camera-to-CT poses as position + unit quaternion (w, x, y, z).
"""

__version__ = "0.1.0"
