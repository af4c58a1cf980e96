-- A SQLite database as airloc made it at schema version 5, before Alembic (init_schema of commit
-- 4613461, its version in the schema_version table), with a row or so per table; dumped with
-- sqlite3's iterdump. tests/test_web_db.py bridges it to the Alembic revisions.
BEGIN TRANSACTION;
CREATE TABLE agent_jobs (
	id INTEGER NOT NULL, 
	job_id INTEGER NOT NULL, 
	study_id VARCHAR(40) NOT NULL, 
	agent VARCHAR(128) NOT NULL, 
	game_key VARCHAR(200) NOT NULL, 
	game JSON NOT NULL, 
	priority VARCHAR(12) NOT NULL, 
	status VARCHAR(8) NOT NULL, 
	computed BOOLEAN, 
	error TEXT, 
	attempts INTEGER NOT NULL, 
	claimed_by VARCHAR(128), 
	created_at DATETIME NOT NULL, 
	started_at DATETIME, 
	heartbeat_at DATETIME, 
	finished_at DATETIME, 
	PRIMARY KEY (id), 
	FOREIGN KEY(study_id) REFERENCES studies (id)
);
INSERT INTO "agent_jobs" VALUES(1,1,'old','random','g1','{}','batch','queued',NULL,NULL,0,NULL,'2030-01-01 00:00:00.000000',NULL,NULL,NULL);
CREATE TABLE agents (
	name VARCHAR(128) NOT NULL, 
	spec VARCHAR(1000) NOT NULL, 
	kind VARCHAR(40) NOT NULL, 
	checkpoint_path VARCHAR(1000), 
	checkpoint_sha256 VARCHAR(64), 
	origin VARCHAR(12) NOT NULL, 
	study_id VARCHAR(40), 
	meta JSON, 
	created_at DATETIME NOT NULL, 
	PRIMARY KEY (name), 
	FOREIGN KEY(study_id) REFERENCES studies (id)
);
INSERT INTO "agents" VALUES('random','random','random',NULL,NULL,'study',NULL,NULL,'2030-01-01 00:00:00.000000');
CREATE TABLE events (
	id INTEGER NOT NULL, 
	study_id VARCHAR(40) NOT NULL, 
	participant_id INTEGER, 
	play_id INTEGER, 
	kind VARCHAR(32) NOT NULL, 
	at DATETIME NOT NULL, 
	client_ms FLOAT, 
	detail JSON, 
	PRIMARY KEY (id), 
	FOREIGN KEY(study_id) REFERENCES studies (id), 
	FOREIGN KEY(participant_id) REFERENCES participants (id), 
	FOREIGN KEY(play_id) REFERENCES plays (id)
);
INSERT INTO "events" VALUES(1,'old',1,1,'page_load','2030-01-01 00:00:00.000000',NULL,'{}');
CREATE TABLE games (
	"key" VARCHAR(200) NOT NULL, 
	dataset_hash VARCHAR(64) NOT NULL, 
	area_id VARCHAR(200) NOT NULL, 
	split VARCHAR(8) NOT NULL, 
	start_row INTEGER NOT NULL, 
	start_col INTEGER NOT NULL, 
	goal_row INTEGER NOT NULL, 
	goal_col INTEGER NOT NULL, 
	max_moves INTEGER NOT NULL, 
	difficulty INTEGER NOT NULL, 
	PRIMARY KEY ("key")
);
INSERT INTO "games" VALUES('g1','abababababababababababababababababababababababababababababababab','area-1','test',0,0,1,1,10,1);
CREATE TABLE login_attempts (
	id INTEGER NOT NULL, 
	username VARCHAR(64) NOT NULL, 
	client VARCHAR(64) NOT NULL, 
	ok BOOLEAN NOT NULL, 
	at DATETIME NOT NULL, 
	PRIMARY KEY (id)
);
CREATE TABLE moves (
	id INTEGER NOT NULL, 
	play_id INTEGER NOT NULL, 
	step INTEGER NOT NULL, 
	action INTEGER NOT NULL, 
	from_row INTEGER NOT NULL, 
	from_col INTEGER NOT NULL, 
	to_row INTEGER NOT NULL, 
	to_col INTEGER NOT NULL, 
	outcome VARCHAR(16) NOT NULL, 
	server_at DATETIME NOT NULL, 
	reaction_ms FLOAT, 
	time_left_s FLOAT, 
	probs JSON, 
	think_ms FLOAT, 
	PRIMARY KEY (id), 
	UNIQUE (play_id, step), 
	FOREIGN KEY(play_id) REFERENCES plays (id)
);
INSERT INTO "moves" VALUES(1,1,0,3,0,0,1,1,'success','2030-01-01 00:00:00.000000',812.5,59.0,NULL,NULL);
CREATE TABLE participants (
	id INTEGER NOT NULL, 
	study_id VARCHAR(40) NOT NULL, 
	external_id VARCHAR(128) NOT NULL, 
	id_source VARCHAR(16) NOT NULL, 
	prolific_study_id VARCHAR(128), 
	prolific_session_id VARCHAR(128), 
	cookie_hash VARCHAR(64) NOT NULL, 
	state VARCHAR(16) NOT NULL, 
	completion_code VARCHAR(64) NOT NULL, 
	consented_at DATETIME NOT NULL, 
	last_seen_at DATETIME NOT NULL, 
	scored_started_at DATETIME, 
	finished_at DATETIME, 
	user_agent VARCHAR(400), 
	resume_code VARCHAR(16), 
	pilot BOOLEAN DEFAULT false NOT NULL, 
	device JSON, 
	comprehension_at DATETIME, 
	questionnaire JSON, 
	questionnaire_at DATETIME, 
	PRIMARY KEY (id), 
	UNIQUE (study_id, external_id), 
	FOREIGN KEY(study_id) REFERENCES studies (id), 
	UNIQUE (cookie_hash)
);
INSERT INTO "participants" VALUES(1,'old','p1','param',NULL,NULL,'abababababababababababababababababababababababababababababababab','finished','CODE1','2030-01-01 00:00:00.000000','2030-01-01 00:00:00.000000',NULL,'2030-01-01 00:00:00.000000',NULL,'RC1',0,NULL,NULL,'{"age": "30"}',NULL);
CREATE TABLE patch_tokens (
	token VARCHAR(64) NOT NULL, 
	play_id INTEGER NOT NULL, 
	role VARCHAR(8) NOT NULL, 
	"row" INTEGER NOT NULL, 
	col INTEGER NOT NULL, 
	PRIMARY KEY (token), 
	UNIQUE (play_id, role, "row", col), 
	FOREIGN KEY(play_id) REFERENCES plays (id)
);
INSERT INTO "patch_tokens" VALUES('pt1',1,'goal',1,1);
CREATE TABLE plays (
	id INTEGER NOT NULL, 
	token VARCHAR(64) NOT NULL, 
	study_id VARCHAR(40), 
	game_key VARCHAR(200) NOT NULL, 
	actor VARCHAR(128) NOT NULL, 
	actor_kind VARCHAR(8) NOT NULL, 
	participant_id INTEGER, 
	practice BOOLEAN NOT NULL, 
	ordinal INTEGER NOT NULL, 
	status VARCHAR(10) NOT NULL, 
	time_limit_s FLOAT, 
	created_at DATETIME NOT NULL, 
	started_at DATETIME, 
	deadline_at DATETIME, 
	ended_at DATETIME, 
	outcome VARCHAR(16), 
	n_moves INTEGER NOT NULL, 
	final_row INTEGER, 
	final_col INTEGER, 
	meta JSON, 
	PRIMARY KEY (id), 
	UNIQUE (token), 
	FOREIGN KEY(study_id) REFERENCES studies (id), 
	FOREIGN KEY(game_key) REFERENCES games ("key"), 
	FOREIGN KEY(participant_id) REFERENCES participants (id)
);
INSERT INTO "plays" VALUES(1,'tok1','old','g1','p1','human',1,0,0,'finished',60.0,'2030-01-01 00:00:00.000000','2030-01-01 00:00:00.000000',NULL,'2030-01-01 00:00:00.000000','success',1,1,1,NULL);
CREATE TABLE refusals (
	id INTEGER NOT NULL, 
	study_id VARCHAR(40) NOT NULL, 
	at DATETIME NOT NULL, 
	PRIMARY KEY (id), 
	FOREIGN KEY(study_id) REFERENCES studies (id)
);
INSERT INTO "refusals" VALUES(1,'old','2030-01-01 00:00:00.000000');
CREATE TABLE researcher_credentials (
	username VARCHAR(64) NOT NULL, 
	password_hash VARCHAR(300) NOT NULL, 
	created_at DATETIME NOT NULL, 
	PRIMARY KEY (username)
);
CREATE TABLE researcher_sessions (
	token_hash VARCHAR(64) NOT NULL, 
	username VARCHAR(64) NOT NULL, 
	csrf_token VARCHAR(64) NOT NULL, 
	created_at DATETIME NOT NULL, 
	last_seen_at DATETIME NOT NULL, 
	expires_at DATETIME NOT NULL, 
	PRIMARY KEY (token_hash)
);
CREATE TABLE schema_version (version INTEGER NOT NULL);
INSERT INTO "schema_version" VALUES(5);
CREATE TABLE studies (
	id VARCHAR(40) NOT NULL, 
	title VARCHAR(200) NOT NULL, 
	definition JSON NOT NULL, 
	definition_sha256 VARCHAR(64) NOT NULL, 
	dataset_hash VARCHAR(64) NOT NULL, 
	is_open BOOLEAN NOT NULL, 
	created_at DATETIME NOT NULL, 
	updated_at DATETIME NOT NULL, 
	pilot_token VARCHAR(64), 
	PRIMARY KEY (id)
);
INSERT INTO "studies" VALUES('old','Old study','{"id": "old"}','abababababababababababababababababababababababababababababababab','abababababababababababababababababababababababababababababababab',1,'2030-01-01 00:00:00.000000','2030-01-01 00:00:00.000000',NULL);
CREATE INDEX ix_login_attempts_at ON login_attempts (at);
CREATE UNIQUE INDEX ux_agent_jobs_open ON agent_jobs (study_id, agent, game_key) WHERE status IN ('queued', 'running');
CREATE INDEX ix_agent_jobs_claim ON agent_jobs (status, priority, id);
CREATE INDEX ix_agent_jobs_study_agent ON agent_jobs (study_id, agent, job_id);
CREATE INDEX ix_plays_participant ON plays (participant_id);
CREATE UNIQUE INDEX ux_plays_agent_game ON plays (actor, game_key) WHERE actor_kind = 'agent';
CREATE INDEX ix_plays_study_game ON plays (study_id, game_key);
CREATE INDEX ix_events_participant ON events (participant_id);
COMMIT;
