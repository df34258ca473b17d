-- Every change of a deployment, kept (GET /v1/deployments/{name}/history,
-- POST /v1/deployments/{name}/rollback). One row per revision of a name:
-- `from_controller_id` is what the change replaced (NULL when it created
-- the name), `to_controller_id` what it deployed. No foreign keys to
-- controllers: the history outlives a deleted controller. Replicas need no
-- trigger here: the change of `deployments` itself notifies them.
CREATE TABLE deployment_changes (
    name               TEXT    NOT NULL,
    revision           BIGINT  NOT NULL,
    from_controller_id TEXT,
    to_controller_id   TEXT    NOT NULL,
    action             TEXT    NOT NULL CHECK (action IN ('deploy', 'rollback', 'recorded')),
    changed_by         TEXT    NOT NULL,
    request_id         TEXT,
    changed_at         TEXT    NOT NULL DEFAULT
        to_char(statement_timestamp() AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"'),
    PRIMARY KEY (name, revision)
);

-- Deployments made before the history existed: their current revision is
-- recorded as it stands ('recorded'); what it replaced is unknown.
INSERT INTO deployment_changes (name, revision, from_controller_id, to_controller_id,
                                action, changed_by, changed_at)
SELECT name, revision, NULL, controller_id, 'recorded', 'migration', updated_at
FROM deployments;
