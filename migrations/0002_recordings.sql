-- 0002: what the recorder knows about each MCAP file beyond 0001's columns.
-- Self-contained (only adds columns to `recordings`), so it can be renumbered on merge.
-- Never edit this file once landed: add a new numbered migration instead.

-- Messages in the file (for a recovered file: the messages readable up to its last
-- complete chunk).
ALTER TABLE recordings ADD COLUMN messages INTEGER;
-- Why the file ended (server stopped, size or time limit) or, for a recovered file, what
-- was readable and what was not.
ALTER TABLE recordings ADD COLUMN note TEXT;
