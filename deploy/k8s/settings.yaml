# Settings the workers, the dashboard and the submit Job share. Every pod that runs a
# farm image takes all of them with `envFrom`, so the keys are the environment
# variables themselves and a setting added here reaches every pod, the one-off submit
# Job included (a Job that copied values by hand would plan into another output root).
#
# The output root is a path on the farm-output volume, or an object store
# (s3://bucket/prefix) with its endpoint here and its credentials in the optional
# Secret farm-s3 (key: credentials, in the AWS shared-credentials format), which the
# pods mount as a file:
#   kubectl -n blanketgen-farm create secret generic farm-s3 \
#     --from-file=credentials=./aws_credentials
apiVersion: v1
kind: ConfigMap
metadata:
  name: farm-settings
  labels:
    app.kubernetes.io/part-of: blanketgen-farm
data:
  # `farm submit` takes its --out from here; the workers and the dashboard open it.
  FARM_OUTPUT_ROOT: /farm/out
  # Empty: AWS S3 itself (or no object store).
  FARM_S3_ENDPOINT: ""
  # Cycles device of the workers: optix (RTX cards), cuda or cpu.
  FARM_DEVICE: optix
