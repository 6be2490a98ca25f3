# Five alerts that matter for an owdl fleet (docs/deployment.md, "Watching a fleet").
# `promtool check rules rules.yml` checks them; tests/examples/test_monitoring_example.py runs it.
groups:
  - name: owdl
    rules:
      - alert: OwdlTeacherDown
        # a teacher Prometheus knows of no longer answers its scrape
        expr: up{job="owdl-teachers"} == 0
        for: 2m
        labels: {severity: page}
        annotations:
          summary: "teacher {{ $labels.robot }} ({{ $labels.instance }}) is down"
          description: "Its metrics endpoint has not answered for 2 minutes; its students get mesh.unavailable."
      - alert: OwdlTeacherBusy
        # more than a fifth of a teacher's localize/transfer requests refused mesh.busy
        expr: |
          sum by (robot) (rate(owdl_teacher_busy_refusals_total[10m]))
            / clamp_min(sum by (robot) (rate(owdl_teacher_requests_total{op=~"localize|transfer"}[10m])), 1e-9)
            > 0.2
        for: 10m
        labels: {severity: ticket}
        annotations:
          summary: "teacher {{ $labels.robot }} refuses {{ $value | humanizePercentage }} of requests as busy"
          description: "Its queue is full: add --transfer-workers, or another teacher with these classes."
      - alert: OwdlSandboxKills
        # questioner children stopped by the sandbox (not by a student leaving)
        expr: sum by (robot, reason) (increase(owdl_teacher_sandbox_kills_total{reason!="cancelled"}[15m])) > 5
        labels: {severity: ticket}
        annotations:
          summary: "teacher {{ $labels.robot }}: {{ $value }} questioners stopped ({{ $labels.reason }}) in 15 minutes"
          description: "Hostile or broken questioners; the teacher's ledger names their requesters."
      - alert: OwdlUnacknowledgedReplies
        # served replies whose delivery receipt has not come
        expr: owdl_teacher_unacknowledged_replies > 10
        for: 15m
        labels: {severity: ticket}
        annotations:
          summary: "teacher {{ $labels.robot }} has {{ $value }} replies without a delivery receipt"
          description: "Students are not getting (or not acknowledging) what was sent; `owdl audit LEDGER` lists their rows."
      - alert: OwdlLedgerVerifyFailed
        # the ledger's hash chain no longer verifies: rows were changed, removed or lost
        expr: owdl_ledger_verify_ok == 0 or increase(owdl_ledger_verify_failures_total[1h]) > 0
        labels: {severity: page}
        annotations:
          summary: "the ledger of {{ $labels.robot }} fails verification"
          description: "Stop the peer and run `owdl audit LEDGER`; docs/deployment.md says how to recover."
