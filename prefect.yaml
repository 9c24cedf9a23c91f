# Prefect deployment of the nightly rebuild (Prefect 3). `databuild build` runs the same flow
# locally (ephemeral Prefect); this file is for a Prefect server + worker (README: "Operations").
#   prefect work-pool create databuild-local --type process
#   DATABUILD_HOME=/srv/databuild prefect deploy --all      # from this folder
#   prefect worker start --pool databuild-local
# The roots, the runner and every threshold come from conf/pipeline.yaml (`paths`, relative
# to DATABUILD_HOME); a parameter set here overrides it.
name: databuild
prefect-version: 3.9.4

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $DATABUILD_HOME }}"

deployments:
  - name: nightly
    description: Incremental rebuild from raw every night; unchanged work comes from cache, a changed dataset is published as a new version.
    entrypoint: flows/build.py:build_dataset
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
    concurrency_limit: 1            # one run at a time (the output root's lock refuses a second anyway)
    parameters:
      config_path: conf/pipeline.yaml
      lock_wait_s: 3600             # a manual build still running: wait up to an hour, then refuse
    work_pool:
      name: databuild-local
