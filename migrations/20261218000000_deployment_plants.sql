-- A deployment name is bound to the plant it drives, and can be undeployed.
--
-- `deployments.plant` is the plant the name drives (`system:<name>` when
-- the job declares one, else `sha256:` of the job's target section and
-- state set), `plant_label` its name for people. A controller made for
-- another plant is deployed under the name only when the request says
-- `rebind` (recorded as such). Undeploying keeps the row with no
-- controller: the name keeps its plant and its history, its revisions go
-- on, and no controller is held by it any more.
--
-- Deployments made before this migration have no plant: they are bound at
-- their next change, to the plant of the controller they serve then.
--
-- SQLite cannot drop a NOT NULL or alter a CHECK, so both tables are
-- rebuilt (nothing refers to them) and every row copied as it is.

CREATE TABLE new_deployments (
    name          TEXT    PRIMARY KEY,
    -- NULL once undeployed.
    controller_id TEXT    REFERENCES controllers (id),
    -- Incremented by every change, so clients can tell swaps apart.
    revision      INTEGER NOT NULL DEFAULT 1,
    created_at    TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    updated_at    TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    plant         TEXT,
    plant_label   TEXT
);
INSERT INTO new_deployments (name, controller_id, revision, created_at, updated_at)
SELECT name, controller_id, revision, created_at, updated_at FROM deployments;
DROP TABLE deployments;
ALTER TABLE new_deployments RENAME TO deployments;

-- `to_controller_id` is NULL for an undeploy (and only then); `plant` is
-- the plant the name is bound to after the change (NULL before binding).
CREATE TABLE new_deployment_changes (
    name               TEXT    NOT NULL,
    revision           INTEGER NOT NULL,
    from_controller_id TEXT,
    to_controller_id   TEXT,
    action             TEXT    NOT NULL CHECK (action IN
                           ('deploy', 'rebind', 'rollback', 'undeploy', 'recorded')),
    changed_by         TEXT    NOT NULL,
    request_id         TEXT,
    changed_at         TEXT    NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    plant              TEXT,
    plant_label        TEXT,
    PRIMARY KEY (name, revision),
    CHECK ((action = 'undeploy') = (to_controller_id IS NULL))
);
INSERT INTO new_deployment_changes (name, revision, from_controller_id, to_controller_id,
                                    action, changed_by, request_id, changed_at)
SELECT name, revision, from_controller_id, to_controller_id, action, changed_by, request_id,
       changed_at
FROM deployment_changes;
DROP TABLE deployment_changes;
ALTER TABLE new_deployment_changes RENAME TO deployment_changes;
