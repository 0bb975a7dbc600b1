"""Errors of the server package (translated to 4xx JSON bodies by the app).

Each error carries the HTTP status it becomes, a stable machine-readable `code` and the
`field` it concerns (dotted path into the request, or None), so the REST layer and the UI can
show the same clear message.
"""

from __future__ import annotations

from mapping.errors import ReplicaError


class ServerError(ReplicaError):
    """Base of the errors raised by `server`."""

    status: int = 400
    code: str = "bad_request"

    def __init__(self, message: str, *, field: str | None = None, code: str | None = None):
        super().__init__(message)
        self.message = message
        self.field = field
        if code is not None:
            self.code = code


class SettingsError(ServerError, ValueError):
    """Invalid settings (the message names the setting)."""

    code = "invalid_settings"


class InvalidInputError(ServerError, ValueError):
    """A value is malformed or out of range (422)."""

    status = 422
    code = "validation_error"


class NotFoundError(ServerError, LookupError):
    """Unknown workspace, keypoint, map or robot (404)."""

    status = 404
    code = "not_found"


class ForbiddenError(ServerError):
    """The account's role does not allow the command (403)."""

    status = 403
    code = "forbidden"


class ConflictError(ServerError):
    """The request conflicts with what is stored or running (409): duplicates, too few shared
    keypoints, stale or inadmissible maps, e-stop active."""

    status = 409
    code = "conflict"


class FitError(ServerError):
    """A map could not be fitted from the given keypoints and options (422, says why)."""

    status = 422
    code = "fit_failed"
