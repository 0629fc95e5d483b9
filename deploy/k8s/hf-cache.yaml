# The Hugging Face cache of the replicas (HF_HOME): the weights are fetched from the hub once
# (about 1.2 GB with the detector) and survive pod restarts. ReadWriteOnce: the replicas share
# it on one node (kind, minikube, k3s, a one-node cluster). Across nodes, use a storage class
# with ReadWriteMany here; or, offline, fill the volume once with the weights and set
# HF_HUB_OFFLINE=1 in deployment.yaml.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: msg-hf-cache
  labels:
    app.kubernetes.io/name: msg-server
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 5Gi
