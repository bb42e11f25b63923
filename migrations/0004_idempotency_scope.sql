-- 0004: idempotency keys scoped to their caller, with the request they stand for.
-- From this version the server stores `idempotency_key` as "<token name>:<key>" (token names
-- cannot contain ':'), so one caller's key never returns another caller's job, and
-- `idempotency_fingerprint` as the SHA-256 of the request's kind and params, so a reused key
-- with a different body is refused (422) instead of silently returning the first job. Keys
-- expire (the server's idempotency_ttl_s): an expired key is cleared when it is next used.
-- Keys stored before this migration were not scoped; they are cleared, so none can be
-- matched by a caller it did not belong to.
ALTER TABLE jobs ADD COLUMN idempotency_fingerprint TEXT;
UPDATE jobs SET idempotency_key = NULL WHERE idempotency_key IS NOT NULL;
