"""Settings of the ui service (``EMS_`` prefix, like every service)."""

from __future__ import annotations

from pydantic import Field

from shared.settings import ClientUrls, ServiceSettings


class UiSettings(ServiceSettings, ClientUrls):
    """Where the services are (``EMS_*_URL``), the token, and how the page reads them.

    ``EMS_API_TOKEN`` set: every ``/api/…`` read needs a session cookie (from the login form,
    which posts the token as a bearer header) or the bearer token itself.
    """

    gateway_url: str | None = Field(
        default=None, description="a building gateway (EMS_GATEWAY_URL); unset: the twin at "
        "EMS_TWIN_URL is asked for live forecasts and point qualities")
    ui_history_points: int = Field(
        default=1000, ge=16, le=20_000,
        description="most points per series a history answer holds (min/max buckets)")
    ui_csv_max_rows: int = Field(
        default=100_000, ge=1, le=1_000_000,
        description="most rows of a full-resolution history CSV (`resolution=full`); a "
        "longer period is refused with 422 (a year of half-hour steps is 17,520 rows)")
    ui_poll_s: float = Field(
        default=2.0, gt=0, le=600,
        description="how often the live-update stream asks the datastore for a new step [s]")
    ui_session_hours: float = Field(
        default=12.0, gt=0, le=24 * 30, description="lifetime of a login session cookie [h]")
    ui_cookie_secure: bool = Field(
        default=False, description="mark the session cookie Secure (behind a TLS proxy; "
                                   "always when the ui serves TLS itself)")

    @property
    def cookie_secure(self) -> bool:
        """The session cookie is ``Secure`` behind a TLS proxy or when the ui serves TLS."""
        return self.ui_cookie_secure or self.tls_cert_file is not None
