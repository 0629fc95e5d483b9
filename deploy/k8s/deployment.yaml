# msg-server replicas on one PostgreSQL database (the msg-store secret's url). Each pod
# advertises its own IP, so a replica can pass a request for a session to the pod holding
# its lease.
#
# The image is the one `docker build -t msg-server .` makes; no registry is assumed, so
# imagePullPolicy is IfNotPresent and the image must be on the nodes or in a registry:
#   kind load docker-image msg-server:latest            (kind)
#   minikube image load msg-server:latest               (minikube)
#   docker save msg-server:latest | sudo k3s ctr images import -   (k3s)
#   docker tag msg-server REGISTRY/msg-server:TAG && docker push REGISTRY/msg-server:TAG
#     and set `image:` below to it (a new tag per build: IfNotPresent keeps an old :latest)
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
      securityContext:
        # The image's user; fsGroup makes the cache volume writable for it.
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: msg-server
          image: msg-server:latest
          imagePullPolicy: IfNotPresent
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
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: hf-cache
              mountPath: /data/hf
            - name: tmp
              mountPath: /tmp
          # Traffic only once the model is loaded and warmed up (the first start downloads
          # the weights first: no liveness failure meanwhile, /health answers throughout).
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
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 8Gi
      volumes:
        - name: hf-cache
          persistentVolumeClaim:
            claimName: msg-hf-cache
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
