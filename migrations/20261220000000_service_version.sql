-- The release that last migrated this database (one row), so that an older
-- binary that finds migrations it does not know can say which release it
-- would need instead of only refusing.
CREATE TABLE service_version (
    id          INTEGER NOT NULL PRIMARY KEY CHECK (id = 1),
    version     TEXT    NOT NULL,
    migrated_at TEXT    NOT NULL
);
