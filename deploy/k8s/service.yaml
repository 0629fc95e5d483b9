# The replicas behind one address. kube-proxy balances connections, not sessions: a request
# that reaches a replica not holding its session is passed to the one that does (README:
# Replicas). For session affinity put deploy/nginx/msg-server.conf in front (an nginx
# Deployment with `server msg-server-headless...` upstreams) or an ingress that hashes on
# the path.
apiVersion: v1
kind: Service
metadata:
  name: msg-server
spec:
  selector:
    app: msg-server
  ports:
    - name: http
      port: 8080
      targetPort: http
