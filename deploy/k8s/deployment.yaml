# msg-server replicas on one PostgreSQL database (the msg-store secret). Each pod advertises
# its own IP, so a replica can pass a request for a session to the pod holding its lease.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: msg-server
  labels:
    app: msg-server
spec:
  replicas: 2
  selector:
    matchLabels:
      app: msg-server
  template:
    metadata:
      labels:
        app: msg-server
    spec:
      # SIGTERM: open requests finish, then the leases are released (others take over at once).
      terminationGracePeriodSeconds: 60
      containers:
        - name: msg-server
          image: msg-server:latest
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8080
          env:
            - name: MSG_STORE
              valueFrom:
                secretKeyRef:
                  name: msg-store
                  key: url
            - name: POD_IP
              valueFrom:
                fieldRef:
                  fieldPath: status.podIP
            - name: MSG_ADVERTISE_URL
              value: http://$(POD_IP):8080
            - name: MSG_LEASE_TTL
              value: 10s
            - name: HF_HOME
              value: /data/hf
          volumeMounts:
            - name: hf-cache
              mountPath: /data/hf
          # Traffic only once the model is loaded and warmed up.
          readinessProbe:
            httpGet:
              path: /ready
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /health
              port: http
            initialDelaySeconds: 10
            periodSeconds: 10
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
      volumes:
        - name: hf-cache
          emptyDir: {}
