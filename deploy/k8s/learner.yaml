# The learner's side of a run: `orchestrator up` with its local actors, listening for the actor
# hosts of actors.yaml on mutual TLS with credentials made before the run (the Secret
# ppo-credentials, see docs/DEPLOY.md). A StatefulSet of one, so its run dir on the claim
# outlives the pod: a pod restarted (evicted, rescheduled, crashed) runs the same command and
# `up` resumes the run from its checkpoint. Kubernetes sends SIGTERM, then SIGKILL after the
# grace period; `up` writes the checkpoint and model within 15 s.
apiVersion: v1
kind: Service
metadata:
  name: ppo-learner
  labels: {app.kubernetes.io/name: ppo, app.kubernetes.io/component: learner}
spec:
  selector: {app.kubernetes.io/name: ppo, app.kubernetes.io/component: learner}
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: ppo-learner
  labels: {app.kubernetes.io/name: ppo, app.kubernetes.io/component: learner}
spec:
  serviceName: ppo-learner
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: ppo, app.kubernetes.io/component: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: ppo, app.kubernetes.io/component: learner}
    spec:
      terminationGracePeriodSeconds: 60
      containers:
        - name: learner
          # `make image`'s name; push it to your registry and name that here (or with
          # kustomize's `images:`).
          image: localhost/ppo-iox:0.1.0
          args:
            - up
            - --listen
            - tls/0.0.0.0:7447
            - --credentials
            - /credentials
            - --run-dir
            - /runs/run
            - --actors
            - "1"
            - --task
            - Hopper
            - --total-steps
            - "1000000"
          ports:
            - name: zenoh
              containerPort: 7447
          # Ready once it listens: the Service then sends the actor hosts to it.
          readinessProbe:
            tcpSocket: {port: zenoh}
            periodSeconds: 2
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
          volumeMounts:
            - {name: runs, mountPath: /runs}
            - {name: credentials, mountPath: /credentials, readOnly: true}
            - {name: shm, mountPath: /dev/shm}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: credentials
          secret:
            secretName: ppo-credentials
            defaultMode: 0400
            items:
              - {key: credentials.toml, path: credentials.toml}
              - {key: listener.toml, path: listener.toml}
        # iceoryx2's shared memory: a few MB per actor.
        - name: shm
          emptyDir: {medium: Memory, sizeLimit: 1Gi}
        - name: tmp
          emptyDir: {}
  volumeClaimTemplates:
    - metadata:
        name: runs
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 2Gi}
