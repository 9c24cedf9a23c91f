# Prefect deployment of the nightly rebuild. `databuild build` runs the same flow locally
# (ephemeral Prefect, no server); this file is for teams that run a Prefect server + worker.
name: databuild
prefect-version: 3.9.4

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $DATABUILD_HOME }}"

deployments:
  - name: nightly
    description: Incremental rebuild from raw every night; unchanged work comes from cache.
    entrypoint: flows/build.py:build_dataset
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
    parameters:
      raw_root: data/raw          # as conf/pipeline.yaml paths.raw
      calib_root: data/calib      # paths.calib
      out_root: data/out          # paths.out
      config_path: conf/pipeline.yaml
    work_pool:
      name: databuild-local
