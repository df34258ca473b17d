-- A deployment name is bound to the plant it drives, and can be undeployed
-- (the SQLite migration of the same version says more; Postgres alters the
-- tables in place). The `deployments` trigger notifies an undeploy as it
-- does any other change: it is an UPDATE that leaves no controller.
ALTER TABLE deployments ALTER COLUMN controller_id DROP NOT NULL;
ALTER TABLE deployments ADD COLUMN plant TEXT;
ALTER TABLE deployments ADD COLUMN plant_label TEXT;

ALTER TABLE deployment_changes ALTER COLUMN to_controller_id DROP NOT NULL;
ALTER TABLE deployment_changes ADD COLUMN plant TEXT;
ALTER TABLE deployment_changes ADD COLUMN plant_label TEXT;
ALTER TABLE deployment_changes DROP CONSTRAINT deployment_changes_action_check;
ALTER TABLE deployment_changes ADD CONSTRAINT deployment_changes_action_check
    CHECK (action IN ('deploy', 'rebind', 'rollback', 'undeploy', 'recorded'));
ALTER TABLE deployment_changes ADD CONSTRAINT deployment_changes_undeploy_check
    CHECK ((action = 'undeploy') = (to_controller_id IS NULL));
