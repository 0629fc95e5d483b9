# PostgreSQL for the replicas: one pod (StatefulSet) with its data on a persistent volume
# (10 GiB from the cluster's default storage class), behind the Service `msg-postgres` that
# secret.yaml's url names. Credentials from the msg-store secret.
apiVersion: v1
kind: Service
metadata:
  name: msg-postgres
  labels:
    app.kubernetes.io/name: msg-postgres
spec:
  selector:
    app.kubernetes.io/name: msg-postgres
  ports:
    - name: postgres
      port: 5432
      targetPort: postgres
---
# The StatefulSet's own (headless) Service: a stable DNS name for its pod.
apiVersion: v1
kind: Service
metadata:
  name: msg-postgres-headless
  labels:
    app.kubernetes.io/name: msg-postgres
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: msg-postgres
  ports:
    - name: postgres
      port: 5432
      targetPort: postgres
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: msg-postgres
  labels:
    app.kubernetes.io/name: msg-postgres
spec:
  serviceName: msg-postgres-headless
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: msg-postgres
  template:
    metadata:
      labels:
        app.kubernetes.io/name: msg-postgres
    spec:
      terminationGracePeriodSeconds: 60
      containers:
        - name: postgres
          image: postgres:16
          imagePullPolicy: IfNotPresent
          # A write cut off mid-transaction (its replica partitioned away) holds the lease
          # row's lock until the server notices; this ends such a transaction after 10 s, so
          # another replica can take the session over (README: Replicas).
          args: ["postgres", "-c", "idle_in_transaction_session_timeout=10s"]
          ports:
            - name: postgres
              containerPort: 5432
          env:
            - name: POSTGRES_USER
              valueFrom:
                secretKeyRef:
                  name: msg-store
                  key: postgres-user
            - name: POSTGRES_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: msg-store
                  key: postgres-password
            - name: POSTGRES_DB
              valueFrom:
                secretKeyRef:
                  name: msg-store
                  key: postgres-db
            # A subdirectory: the volume's root may hold lost+found.
            - name: PGDATA
              value: /var/lib/postgresql/data/pgdata
          volumeMounts:
            - name: data
              mountPath: /var/lib/postgresql/data
          readinessProbe:
            exec:
              command: ["sh", "-c", 'pg_isready -U "$POSTGRES_USER" -d "$POSTGRES_DB"']
            periodSeconds: 5
            failureThreshold: 3
          livenessProbe:
            exec:
              command: ["sh", "-c", 'pg_isready -U "$POSTGRES_USER" -d "$POSTGRES_DB"']
            initialDelaySeconds: 30
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: 250m
              memory: 256Mi
            limits:
              memory: 1Gi
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 10Gi
