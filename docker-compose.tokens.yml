# Named tokens with scopes for the compose stack (issue 28), on top of docker-compose.yml
# (and docker-compose.tls.yml): the token store of `ems token create` and its HMAC key reach
# every service as two more compose secrets, so a dashboard can hold a `read` token and an
# operator an `operate` one while the stack's own API token (secrets/api_token) stays the
# admin token. The services read the store again when it changes: a token created or revoked
# on the host counts at their next request.
#
#   EMS_TOKEN_STORE_FILE=$PWD/secrets/ems-tokens.json ems token create dash --scope read
#   chown 10001 secrets/ems-tokens.json*       # both stay mode 0600: the store refuses others
#   docker compose -f docker-compose.yml -f docker-compose.tls.yml -f docker-compose.tokens.yml up -d
#
# The key must sit beside the store as <store>.key (shared.auth.key_path): both secrets are
# mounted under /run/secrets/ with the names the store expects.

x-token-store-env: &token-store-env
  EMS_TOKEN_STORE_FILE: /run/secrets/ems-tokens.json

x-token-store-secrets: &token-store-secrets
  - source: ems_token_store
    target: ems-tokens.json
  - source: ems_token_store_key
    target: ems-tokens.json.key

services:
  datastore:
    environment: *token-store-env
    secrets: *token-store-secrets
  estimator:
    environment: *token-store-env
    secrets: *token-store-secrets
  twin:
    environment: *token-store-env
    secrets: *token-store-secrets
  controller:
    environment: *token-store-env
    secrets: *token-store-secrets
  ui:
    environment: *token-store-env
    secrets: *token-store-secrets

secrets:
  ems_token_store:
    file: ${EMS_SECRETS_DIR:-./secrets}/ems-tokens.json
  ems_token_store_key:
    file: ${EMS_SECRETS_DIR:-./secrets}/ems-tokens.json.key
