"""`create_app(settings)`: the composition root of replica.

Builds the store, the services and the routers; the lifespan opens the store, loads the demo
on first start, and starts the control loop and the UI when the settings ask for them.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

from server import runtime as rt
from server.auth import resolve_token
from server.hot_routes import HotRoutes
from server.http_errors import install_error_handlers
from server.middleware import BodyLimit
from server.security import Security
from server.services import (
    MapService,
    MapServiceConfig,
    Services,
    TeleopConfig,
    TeleopService,
    WorkspaceService,
)
from server.settings import Settings, cell_of
from server.store import Store

log = logging.getLogger(__name__)

API_PREFIX = "/api/v1"
# In the order requests are matched: teleop first, whose routes frontends poll.
ROUTERS = (
    "server.routes.teleop",
    "server.routes.workspaces",
    "server.routes.maps",
    "server.routes.cell",
    "server.routes.recordings",
    "server.routes.capture",
    "server.routes.cameras",
)


def build_services(settings: Settings) -> Services:
    """The store (not yet open) and the services, wired from the settings."""
    token, _ = resolve_token(settings)
    store = Store(settings.db_path)
    workspaces = WorkspaceService(store)
    # The types only (no MuJoCo): `replica serve` and the loop check the models.
    cell = cell_of(settings, check=False)
    # Maps are fitted over the primary's workspace box, and primary targets must lie in it.
    box = cell.primary.box_or(settings.control.workspace_lo_m, settings.control.workspace_hi_m)
    box_lo, box_hi = box.lo_m, box.hi_m
    maps = MapService(
        store,
        workspaces,
        MapServiceConfig(
            default_method=settings.default_method,
            box_lo_m=box_lo,
            box_hi_m=box_hi,
            quality_spacing_m=settings.quality_spacing_m,
            fit_workers=settings.fit_workers,
            fit_in_process=settings.fit_in_process,
        ),
    )
    teleop = TeleopService(
        store,
        workspaces,
        maps,
        TeleopConfig(
            primary_robot=cell.primary.name,
            box_lo_m=box_lo,
            box_hi_m=box_hi,
            max_gradient=settings.control.max_gradient,
        ),
    )
    runtime = rt.Runtime(cell=cell)
    from server.recording.wiring import build_recordings

    return Services(
        settings=settings,
        store=store,
        workspaces=workspaces,
        maps=maps,
        teleop=teleop,
        runtime=runtime,
        token=token,
        recordings=build_recordings(settings, store, maps, runtime),
    )


def create_app(settings: Settings | None = None) -> FastAPI:
    """The replica FastAPI app for `settings` (defaults: `load_settings()`)."""
    if settings is None:
        from server.settings import load_settings

        settings = load_settings()
    services = build_services(settings)
    security = Security.build(settings, services.store, services.token)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        services.store.open()
        security.open()
        # Evaluations run mapping's numba kernels in this process: load them off the event
        # loop now rather than on the first request.
        import threading

        from server import fit_pool

        threading.Thread(target=fit_pool.warm, name="replica-warmup", daemon=True).start()
        try:
            if settings.demo:
                from server.demo import load_demo

                load_demo(services)
            if settings.loop:
                rt.start_loop(settings, services, services.runtime)
            services.recordings.open()
            if settings.ui:
                rt.start_ui(settings, services, services.runtime)
                if services.runtime.ui is not None:
                    from server import ui_proxy

                    ui_proxy.attach(app, services.runtime.ui)
            yield
        finally:
            ui_http = getattr(app.state, "ui_http", None)
            if ui_http is not None:
                await ui_http.aclose()
            services.recordings.close()
            rt.stop(services.runtime, services)
            fit_pool.shutdown()
            security.close()
            services.store.close()

    app = FastAPI(
        title="replica",
        version="1.0.0",
        summary="Teleoperation server: workspaces, fitted maps, pose evaluation, teleop state.",
        lifespan=lifespan,
        separate_input_output_schemas=False,
    )
    app.state.services = services
    app.state.security = security
    install_error_handlers(app)
    from server import ui_proxy
    from server.routes import access, health, stream

    app.include_router(health.router)
    app.include_router(ui_proxy.router)
    app.include_router(access.router, prefix=API_PREFIX)
    app.include_router(stream.router, prefix=API_PREFIX)
    for module in ROUTERS:
        app.include_router(importlib.import_module(module).router, prefix=API_PREFIX)
    app.add_middleware(HotRoutes, prefix=API_PREFIX)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["*"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    _document_models(app)
    return app


def _document_models(app: FastAPI) -> None:
    """Add the models of bodies validated by hand (the evaluate fast path) to the schema."""
    from fastapi.openapi.utils import get_openapi
    from pydantic.json_schema import models_json_schema

    from server.schemas import EvaluateBatch, EvaluateOne

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title,
                version=app.version,
                summary=app.summary,
                routes=app.routes,
                separate_input_output_schemas=False,
            )
            _, defs = models_json_schema(
                [(EvaluateOne, "validation"), (EvaluateBatch, "validation")],
                ref_template="#/components/schemas/{model}",
            )
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for name, model_schema in defs.get("$defs", {}).items():
                components.setdefault(name, model_schema)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
