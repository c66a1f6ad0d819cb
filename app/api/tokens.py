"""Tokens (admin): create, list, revoke."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Response, status

from app.api.deps import ERRORS, CtxDep, PrincipalDep, TokenIdPath, named_examples
from app.schemas import examples as ex
from app.schemas.admin import TokenCreate, TokenCreated, TokenList
from app.services import tokens

router = APIRouter(tags=["alarms and audit"], responses=ERRORS)


@router.post(
    "/v1/tokens",
    response_model=TokenCreated,
    status_code=status.HTTP_201_CREATED,
    summary="Create a token (admin)",
)
def create_token(
    body: Annotated[
        TokenCreate,
        Body(
            openapi_examples=named_examples(
                clinician=("a clinician token", {"role": "clinician", "label": "ward 3"}),
                device=("a device token bound to its session", ex.TOKEN_CREATE_DEVICE),
            )
        ),
    ],
    ctx: CtxDep,
    principal: PrincipalDep,
) -> TokenCreated:
    return tokens.create(ctx, principal, body)


@router.get("/v1/tokens", response_model=TokenList, summary="List tokens (admin)")
def list_tokens(ctx: CtxDep, principal: PrincipalDep) -> TokenList:
    return tokens.list_all(ctx, principal)


@router.delete("/v1/tokens/{token_id}", status_code=status.HTTP_204_NO_CONTENT, summary="Revoke a token")
def revoke_token(token_id: TokenIdPath, ctx: CtxDep, principal: PrincipalDep) -> Response:
    tokens.revoke(ctx, principal, token_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
