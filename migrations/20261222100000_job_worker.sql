-- Which worker process holds a running job (`host-pid`): a worker on the same host that has
-- died is seen at once, one elsewhere by its lapsed heartbeat (issue 18).
ALTER TABLE jobs ADD COLUMN worker TEXT;
