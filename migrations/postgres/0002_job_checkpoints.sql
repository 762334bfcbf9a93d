-- A running fine-tune job's latest checkpoint: a blob (protected from garbage collection
-- while the job is queued or running) and what it holds (JSON: steps, seconds, phase).
ALTER TABLE jobs ADD COLUMN checkpoint_blob TEXT;
ALTER TABLE jobs ADD COLUMN checkpoint TEXT;
