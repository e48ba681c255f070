BEGIN TRANSACTION;
CREATE TABLE calibrations (
    id INTEGER PRIMARY KEY,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    time REAL NOT NULL,
    exposure_ms REAL NOT NULL,
    gain INTEGER NOT NULL,
    ref_r REAL NOT NULL, ref_g REAL NOT NULL, ref_b REAL NOT NULL,
    dark REAL NOT NULL
);
INSERT INTO "calibrations" VALUES(1,1,1700000000.0,10.0,1,500000.0,510000.0,520000.0,100.0);
CREATE TABLE devices (
    id INTEGER PRIMARY KEY,
    created REAL NOT NULL,
    kind TEXT NOT NULL CHECK (kind IN ('port', 'simulator')),
    spec TEXT NOT NULL
);
INSERT INTO "devices" VALUES(1,1.7973414391565659046e+09,'port','{"url": "socket://127.0.0.1:7777"}');
INSERT INTO "devices" VALUES(2,1.79734143915712475778e+09,'simulator','{"material": "glossy-plastic", "noise": true, "speed": 0}');
CREATE TABLE events (
    id INTEGER PRIMARY KEY,
    run_id INTEGER REFERENCES runs(id),
    time REAL NOT NULL,
    kind TEXT NOT NULL,
    data TEXT
);
INSERT INTO "events" VALUES(1,1,1.7973414391603624821e+09,'state','{"state": "created", "previous": null, "reason": null}');
INSERT INTO "events" VALUES(2,1,1.79734143916137051582e+09,'state','{"state": "running", "previous": "created", "reason": null}');
INSERT INTO "events" VALUES(3,1,1.79734143916415190691e+09,'progress','{"done": 3}');
INSERT INTO "events" VALUES(4,NULL,1.79734143916466617579e+09,'service','{"started": true}');
INSERT INTO "events" VALUES(5,2,1.79734143916508936882e+09,'state','{"state": "created", "previous": null, "reason": null}');
INSERT INTO "events" VALUES(6,2,1.79734143916550493237e+09,'state','{"state": "running", "previous": "created", "reason": null}');
INSERT INTO "events" VALUES(7,2,1.79734143916598820681e+09,'state','{"state": "paused", "previous": "running", "reason": "operator"}');
INSERT INTO "events" VALUES(8,3,1.7973414391665670872e+09,'state','{"state": "created", "previous": null, "reason": null}');
INSERT INTO "events" VALUES(9,1,1.79734143916694331173e+09,'state','{"state": "interrupted", "previous": "running", "reason": "the service stopped while the run was running"}');
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
INSERT INTO "meta" VALUES('schema_version','2');
CREATE TABLE plans (
    id INTEGER PRIMARY KEY,
    created REAL NOT NULL,
    json TEXT NOT NULL
);
INSERT INTO "plans" VALUES(1,1.79734143915426087386e+09,'{"format": "gonio-plan", "version": 1, "created": "2025-01-01T00:00:00+00:00", "rate": 0.05, "seed": 0, "block": [10, 10, 10], "rig": {"name": "gonio reference rig", "settle_time": 0.15, "min_arm_angle": 5.0, "azimuth_step": 5.0, "axes": {"light_azimuth": {"min": -180.0, "max": 180.0, "speed": 90.0, "accel": 180.0}, "light_elevation": {"min": 0.0, "max": 80.0, "speed": 59.99999999999999, "accel": 119.99999999999999}, "sensor_azimuth": {"min": -150.0, "max": 150.0, "speed": 90.0, "accel": 180.0}, "sensor_elevation": {"min": 0.0, "max": 80.0, "speed": 59.99999999999999, "accel": 119.99999999999999}}}, "exposure_ms": 10.0, "readout_ms": 50.0, "home_pose_deg": [0.0, 0.0, 0.0, 30.0], "ordering": "nearest-neighbour", "counts": {"valid": 1111432, "sampled": 4, "planned": 4, "unreachable": 0}, "estimated_seconds": 100.0, "full_grid_seconds": 100000.0, "travel_saved": {"random_order_seconds": 200.0, "planned_seconds": 90.0, "seconds": 110.0, "fraction": 0.55}, "entries": [{"entry": 5, "cell": 502775, "pose_deg": [7.52787637, 13.246163269, -11.863268263, 8.396446053]}, {"entry": 7, "cell": 502812, "pose_deg": [13.91363106, 11.946466902, -16.398181377, 10.154941964]}, {"entry": 9, "cell": 502849, "pose_deg": [16.385855964, 10.102651576, -13.779595436, 11.990810775]}, {"entry": 11, "cell": 502886, "pose_deg": [11.614102833, 8.358748267, -7.324970222, 13.270112241]}]}');
CREATE TABLE readings (
    id INTEGER PRIMARY KEY,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    entry INTEGER NOT NULL,
    cell INTEGER NOT NULL,
    la REAL NOT NULL, le REAL NOT NULL, sa REAL NOT NULL, se REAL NOT NULL,
    r REAL NOT NULL, g REAL NOT NULL, b REAL NOT NULL,
    dark REAL NOT NULL,
    full_well REAL NOT NULL,
    exposure_ms REAL NOT NULL,
    gain INTEGER NOT NULL,
    flags INTEGER NOT NULL,
    time REAL NOT NULL,
    reflectance_r REAL, reflectance_g REAL, reflectance_b REAL,
    UNIQUE (run_id, entry)
);
INSERT INTO "readings" VALUES(1,1,5,502775,7.52787637,13.246163269,-11.863268263,8.396446053,1000.0,2000.0,3000.0,100.0,1000000.0,10.0,1,0,1700000000.5,0.0,0.2,3.33333333333333314829e-01);
INSERT INTO "readings" VALUES(2,1,7,502812,13.91363106,11.946466902,-16.398181377,10.154941964,1001.0,2001.0,3001.0,100.0,1000000.0,10.0,1,1,1700000001.5,NULL,NULL,NULL);
INSERT INTO "readings" VALUES(3,1,9,502849,16.385855964,10.102651576,-13.779595436,11.990810775,1002.0,2002.0,3002.0,100.0,1000000.0,10.0,1,2,1700000002.5,0.2,0.2,3.33333333333333314829e-01);
CREATE TABLE runs (
    id INTEGER PRIMARY KEY,
    plan_id INTEGER NOT NULL REFERENCES plans(id),
    device TEXT NOT NULL,
    state TEXT NOT NULL CHECK (state IN ('created', 'running', 'paused', 'completed', 'aborted', 'failed',
                                         'interrupted')),
    created REAL NOT NULL,
    started REAL,
    finished REAL,
    reason TEXT,
    reference TEXT,
    options TEXT NOT NULL DEFAULT '{}'
);
INSERT INTO "runs" VALUES(1,1,'sim:glossy-plastic','interrupted',1.79734143916029906265e+09,1.79734143916137051582e+09,NULL,'the service stopped while the run was running','glossy-plastic','{"exposure_ms": 10}');
INSERT INTO "runs" VALUES(2,1,'socket://127.0.0.1:7777','paused',1.79734143916506481164e+09,1.79734143916550493237e+09,NULL,'operator',NULL,'{}');
INSERT INTO "runs" VALUES(3,1,'sim:fabric','created',1.79734143916654753687e+09,NULL,NULL,NULL,NULL,'{}');
CREATE INDEX events_run ON events(run_id, id);
CREATE INDEX calibrations_run ON calibrations(run_id, id);
COMMIT;
