"""``/v1/patients``: airway maps by patient id, validated on upload, versioned in Redis."""

from __future__ import annotations

import hashlib
import logging
import tempfile
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, File, Query, Response, UploadFile
from pydantic import BaseModel, Field

from breathvl.airway.io import MESH_SUFFIXES, load_map, map_from_blob
from breathvl.airway.map import AirwayMap
from breathvl.airway.validation import validate_map
from breathvl.errors import InvalidAirwayMap
from services.common.map_caches import CacheState, MapCaches
from services.common.maps import MapInfo
from services.common.metrics import ERRORS
from services.common.patients import UnknownPatient, check_patient_id, patient_tag
from services.gateway.rest.deps import (
    AUTH_DETAIL,
    SERVICE,
    State,
    read_upload,
    require_token,
    save_upload,
)
from services.gateway.rest.errors import (
    BAD_MULTIPART,
    STORE_DOWN,
    TOO_LARGE,
    problem,
    rejected,
)

log = logging.getLogger("breathvl.gateway.rest")

router = APIRouter(prefix="/v1/patients", tags=["patients"],
                   responses={401: problem(AUTH_DETAIL), 503: STORE_DOWN},
                   dependencies=[Depends(require_token)])

NO_MAP = "no airway map is stored for this patient id"
BAD_ID = rejected("invalid patient id (or parameter)")


class MapInfoOut(BaseModel):
    """One stored map version (services.common.maps.MapInfo)."""

    patient_id: str
    version: int = Field(description="1, 2, ...; grows with every upload, also across a delete")
    created_at: float = Field(description="Unix time of the upload, s")
    sha256: str = Field(description="of the map blob")
    size_bytes: int = Field(description="of the map blob")
    branches: int
    triangles: int
    orientation: str = Field(description="of the centerline tree: RAS or LPS")
    source: str = Field(description="mesh+centerline or blob")

    @classmethod
    def of(cls, info: MapInfo) -> MapInfoOut:
        return cls(**asdict(info))


class PatientList(BaseModel):
    patients: list[MapInfoOut] = Field(
        description="every patient with a map: its latest version, by patient id")


class PatientMaps(BaseModel):
    patient_id: str
    latest_version: int
    versions: list[MapInfoOut] = Field(description="every stored version, oldest first")


def _without(problems: list[str], folder: Path) -> list[str]:
    """Problems without the temporary folder's path (the client's view: file names)."""
    return [p.replace(f"{folder}/", "").replace(str(folder), ".") for p in problems]


def _checked(build: Callable[[], AirwayMap], folder: Path) -> AirwayMap:
    """Run ``build`` (reading and validating); every failure becomes InvalidAirwayMap."""
    try:
        return build()
    except InvalidAirwayMap as e:
        raise InvalidAirwayMap(_without(e.problems, folder)) from None
    except Exception as e:  # a parser or check that choked on malformed input
        log.warning("map upload could not be read", exc_info=True)
        raise InvalidAirwayMap(_without(
            [f"the map could not be read: {type(e).__name__}: {e}"], folder)) from None


def map_from_files(mesh: UploadFile, centerline: UploadFile, state: State,
                   folder: Path) -> AirwayMap:
    """Write the mesh (keeping its suffix, which picks the format) and the centerline
    into ``folder`` and load them with validation."""
    suffix = Path(mesh.filename or "").suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InvalidAirwayMap(f"mesh: unsupported format {suffix or '(no suffix)'!r}; "
                               f"upload one of {', '.join(MESH_SUFFIXES)}")
    limit, mb = state.max_upload_bytes, state.settings.max_upload_mb
    mesh_path = folder / f"mesh{suffix}"
    save_upload(mesh, mesh_path, limit, mb)
    text = read_upload(centerline, limit, mb)
    try:
        text.decode("utf-8")
    except UnicodeDecodeError:
        raise InvalidAirwayMap("centerline.json is not UTF-8 JSON text") from None
    centerline_path = folder / "centerline.json"
    centerline_path.write_bytes(text)
    amap = _checked(lambda: load_map(mesh_path, centerline_path, validate=True), folder)
    amap.meta = {"source": "mesh+centerline", "mesh_format": suffix}
    return amap


def map_from_blob_upload(blob: UploadFile, state: State, folder: Path) -> AirwayMap:
    data = read_upload(blob, state.max_upload_bytes, state.settings.max_upload_mb)

    def build() -> AirwayMap:
        amap = map_from_blob(data)
        validate_map(amap)
        return amap

    return _checked(build, folder)


@router.post("/{patient_id}/map", status_code=201, response_model=MapInfoOut,
             summary="Upload an airway map (mesh + centerline.json, or a map blob)",
             responses={422: rejected("invalid patient id, or the map failed "
                                      "validation: detail = {message, problems}; nothing stored"),
                        400: BAD_MULTIPART, 413: TOO_LARGE})
def upload_map(
    patient_id: str, response: Response, state: State,
    mesh: Annotated[UploadFile | None, File(
        description=f"surface mesh, mm, CT frame ({', '.join(MESH_SUFFIXES)}; the "
                    "file name's suffix picks the format)")] = None,
    centerline: Annotated[UploadFile | None, File(
        description="centerline.json (version 1), with mesh")] = None,
    blob: Annotated[UploadFile | None, File(
        description="a map blob (breathvl.airway.io.map_to_blob), instead of "
                    "mesh + centerline")] = None,
) -> MapInfoOut:
    """Validate the map (every problem listed on failure) and store it as the
    patient's next version."""
    check_patient_id(patient_id)
    if blob is not None and (mesh is not None or centerline is not None):
        raise InvalidAirwayMap("upload either mesh + centerline or blob, not both")
    if blob is None and (mesh is None or centerline is None):
        raise InvalidAirwayMap("upload both mesh (a surface file) and centerline "
                               "(centerline.json), or one blob")
    with tempfile.TemporaryDirectory(prefix="breathvl-map-") as tmp:
        folder = Path(tmp)
        try:
            if blob is not None:
                amap, source = map_from_blob_upload(blob, state, folder), "blob"
            else:
                assert mesh is not None and centerline is not None
                amap, source = map_from_files(mesh, centerline, state, folder), \
                    "mesh+centerline"
        except InvalidAirwayMap:
            ERRORS.labels(service=SERVICE, kind="invalid_map").inc()
            log.info("map rejected", extra={"patient": patient_tag(patient_id)})
            raise
    info = state.store.put(patient_id, amap, source)
    log.info("map stored", extra={"patient": patient_tag(patient_id), "version": info.version,
                                  "branches": info.branches, "triangles": info.triangles})
    response.headers["Location"] = f"/v1/patients/{patient_id}/map?version={info.version}"
    return MapInfoOut.of(info)


@router.get("", response_model=PatientList, summary="Every patient with a map")
def list_patients(state: State) -> PatientList:
    out = []
    for pid in state.store.patients():
        try:
            out.append(MapInfoOut.of(state.store.info(pid)))
        except UnknownPatient:  # deleted meanwhile
            continue
    return PatientList(patients=out)


@router.get("/{patient_id}", response_model=PatientMaps,
            summary="Every stored map version of a patient",
            responses={404: problem(NO_MAP), 422: BAD_ID})
def get_patient(patient_id: str, state: State) -> PatientMaps:
    versions = state.store.versions(check_patient_id(patient_id))
    if not versions:
        raise UnknownPatient(NO_MAP)
    return PatientMaps(patient_id=patient_id, latest_version=max(v.version for v in versions),
                       versions=[MapInfoOut.of(v) for v in versions])


@router.get("/{patient_id}/map", response_class=Response,
            summary="Download a map blob (application/octet-stream)",
            responses={200: {"content": {"application/octet-stream": {}},
                             "description": "the blob; headers X-Map-Version, X-Map-Sha256"},
                       404: problem("no such patient or version"), 422: BAD_ID})
def download_map(patient_id: str, state: State,
                 version: Annotated[int, Query(ge=0, description="0 = latest")] = 0) -> Response:
    blob, v = state.store.blob(check_patient_id(patient_id), version)
    return Response(content=blob, media_type="application/octet-stream", headers={
        "X-Map-Version": str(v), "X-Map-Sha256": hashlib.sha256(blob).hexdigest(),
        "Content-Disposition": f'attachment; filename="{patient_id}-v{v}.bvlmap"'})


class MapCachesOut(BaseModel):
    """Whether a map version's caches are built (services.common.map_caches)."""

    patient_id: str
    version: int
    state: CacheState = Field(
        description="done: the map's cache job has finished: the semantic atlas of every "
                    "known camera (the default bronchoscope and every camera a session "
                    "used) is stored, so a session opened now gets proposals from its "
                    "first frames; building: a worker runs the job; queued: it waits for "
                    "a live worker; none: no job, or no live worker to run it: the vlm "
                    "service renders the atlas when a session first needs it")


@router.get("/{patient_id}/map/caches", response_model=MapCachesOut,
            summary="Whether a map version's caches (its semantic atlases) are built",
            responses={404: problem("no such patient or version"), 422: BAD_ID})
def map_caches(patient_id: str, state: State,
               version: Annotated[int, Query(ge=0, description="0 = latest")] = 0
               ) -> MapCachesOut:
    v = state.store.resolve(check_patient_id(patient_id), version)
    caches = MapCaches(state.store.redis, state.store.prefix)
    return MapCachesOut(patient_id=patient_id, version=v, state=caches.state(patient_id, v))


@router.delete("/{patient_id}", status_code=204, response_class=Response,
               summary="Delete every map version of a patient",
               responses={404: problem(NO_MAP), 422: BAD_ID})
def delete_patient(patient_id: str, state: State) -> Response:
    removed = state.store.delete(check_patient_id(patient_id))
    log.info("patient deleted", extra={"patient": patient_tag(patient_id), "versions": removed})
    return Response(status_code=204)
