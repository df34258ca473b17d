-- The release that last migrated this database (the SQLite migration of the
-- same version says more).
CREATE TABLE service_version (
    id          BIGINT  NOT NULL PRIMARY KEY CHECK (id = 1),
    version     TEXT    NOT NULL,
    migrated_at TEXT    NOT NULL
);
