# The database credentials: the replicas read `url`, PostgreSQL (postgres.yaml) the other
# three. The url's host is the msg-postgres Service of postgres.yaml. Change the password in
# both places before applying (or create the secret by hand:
#   kubectl create secret generic msg-store \
#     --from-literal=url=postgres://msg:PASSWORD@msg-postgres:5432/msg \
#     --from-literal=postgres-user=msg --from-literal=postgres-password=PASSWORD \
#     --from-literal=postgres-db=msg
# ). With a database of your own, point `url` at it and leave postgres.yaml out.
apiVersion: v1
kind: Secret
metadata:
  name: msg-store
  labels:
    app.kubernetes.io/name: msg-server
type: Opaque
stringData:
  url: postgres://msg:change-me@msg-postgres:5432/msg
  postgres-user: msg
  postgres-password: change-me
  postgres-db: msg
