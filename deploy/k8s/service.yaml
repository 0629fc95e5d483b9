# The replicas behind one address. kube-proxy balances connections, not sessions: a request
# that reaches a replica not holding its session is passed to the one that does (README:
# Replicas). To send each session to its owner directly, put nginx with
# deploy/nginx/msg-server.conf in front, its upstream servers being the pods (e.g. through a
# headless Service), or an ingress that hashes on the session id of the path.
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
