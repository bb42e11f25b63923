-- 0003: a tamper-evident audit log (issue 21, finding 9).
-- Every audit row carries the hash chain of RFC 6962/9162-style leaf hashing
-- (server/store/audit.rs states the exact encoding):
--   leaf      = SHA-256(0x00 || canonical bytes of id, t_ms, actor, role, action, target,
--                         outcome, details)
--   hash      = SHA-256(0x01 || prev_hash || leaf)
--   prev_hash = the previous row's hash (the fixed genesis value for the first row)
-- both as lowercase hex. SQLite cannot compute SHA-256, so the rows that exist when this
-- migration runs are chained by the Rust step that follows it in the same transaction
-- (`store::audit::chain_unchained`, called by `store::migrate` after migration 3).
-- Never edit this file once landed: add a new numbered migration instead.

ALTER TABLE audit_log ADD COLUMN prev_hash TEXT;
ALTER TABLE audit_log ADD COLUMN hash TEXT;

-- Two rows can never claim the same predecessor: a second writer racing for the same place
-- fails instead of forking the chain (audit::record also takes the write lock first).
CREATE UNIQUE INDEX audit_log_prev_hash ON audit_log (prev_hash);

-- The `token.create` row of a token (its `details.token_hash`), found without a scan: a
-- token is accepted only when its creation is in the chain (audit::token_is_vouched).
CREATE INDEX audit_log_token_hash ON audit_log (json_extract(details, '$.token_hash'))
    WHERE action = 'token.create';
