# Actor hosts: each pod runs `orchestrator join` with K actors for the learner of learner.yaml,
# through its Service. `kubectl scale deployment ppo-actors --replicas=N` adds or removes hosts
# while the run goes (a removed one leaves in order on SIGTERM; one that vanishes is evicted
# when its lease runs out). Ready while the host is in the run (join --ready-file).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: ppo-actors
  labels: {app.kubernetes.io/name: ppo, app.kubernetes.io/component: actors}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: ppo, app.kubernetes.io/component: actors}
  template:
    metadata:
      labels: {app.kubernetes.io/name: ppo, app.kubernetes.io/component: actors}
    spec:
      terminationGracePeriodSeconds: 30
      containers:
        - name: actors
          image: localhost/ppo-iox:0.1.0
          args:
            - join
            - --connect
            - tls/ppo-learner:7447
            - --credentials
            - /credentials/credentials.toml
            - --actors
            - "2"
            - --ready-file
            - /tmp/joined
            - --patience
            - "600"
          readinessProbe:
            exec:
              command: [/opt/ppo-iox/bin/orchestrator, ready, /tmp/joined]
            periodSeconds: 5
          resources:
            requests: {cpu: "2", memory: 1Gi}
            limits: {cpu: "2", memory: 2Gi}
          volumeMounts:
            - {name: credentials, mountPath: /credentials, readOnly: true}
            - {name: shm, mountPath: /dev/shm}
            - {name: tmp, mountPath: /tmp}
      volumes:
        # The joiners' file alone: the listener's key stays with the learner.
        - name: credentials
          secret:
            secretName: ppo-credentials
            defaultMode: 0400
            items:
              - {key: credentials.toml, path: credentials.toml}
        - name: shm
          emptyDir: {medium: Memory, sizeLimit: 512Mi}
        - name: tmp
          emptyDir: {}
