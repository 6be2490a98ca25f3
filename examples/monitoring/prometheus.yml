# Prometheus for an owdl fleet (docs/deployment.md, "Watching a fleet").
#
# Teachers are found by file-based service discovery: `refresh-targets.sh` writes
# targets/teachers.json from `owdl peers --format prometheus-sd` (every teacher started with
# --metrics HOST:PORT announces that endpoint beside its card). Students and routers do not
# announce themselves: list them in targets/students.json and targets/routers.json by hand
# (same format: [{"targets": ["host:port"], "labels": {"robot": "s1", "fleet": "lab"}}]).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - rules.yml

scrape_configs:
  - job_name: owdl-teachers
    file_sd_configs:
      - files: [targets/teachers.json]
        refresh_interval: 30s
  - job_name: owdl-students
    file_sd_configs:
      - files: [targets/students.json]
  - job_name: owdl-routers
    file_sd_configs:
      - files: [targets/routers.json]
