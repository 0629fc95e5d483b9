# The database URL of the replicas. Replace the value (or create the secret by hand:
#   kubectl create secret generic msg-store --from-literal=url=postgres://USER:PASSWORD@HOST:5432/DB)
apiVersion: v1
kind: Secret
metadata:
  name: msg-store
type: Opaque
stringData:
  url: postgres://msg:change-me@postgres:5432/msg
