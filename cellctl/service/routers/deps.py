"""Dependencies shared by the routers (Annotated aliases)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from cellctl.persistence.store import ResultStore
from cellctl.service.controller import CellController
from cellctl.service.events import EventHub


def _controller(request: Request) -> CellController:
    controller: CellController = request.app.state.controller
    return controller


def _store(request: Request) -> ResultStore:
    store: ResultStore = request.app.state.store
    return store


def _hub(request: Request) -> EventHub:
    hub: EventHub = request.app.state.hub
    return hub


Controller = Annotated[CellController, Depends(_controller)]
Store = Annotated[ResultStore, Depends(_store)]
Hub = Annotated[EventHub, Depends(_hub)]
