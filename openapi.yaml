openapi: 3.1.0
info:
  title: cbc-transfer
  version: 0.3.0
  summary: Transfer certified safety controllers to changed systems.
  description: |
    Submit a transfer job (a source system with a controller proven safe by a
    control barrier certificate, and a changed target system). The service
    trains a neural controller for the target and proves the certificate
    still holds for it — or reports honestly that it could not
    (`not_certified`). Certified controllers can be queried (`/control`) and
    deployed behind a name.

    **Verdicts**: `certified` (every bound behind it is derived or exact),
    `certified_under_assumptions` (the bound closed only because a declared
    Lipschitz constant was used where nothing could be derived: it holds only
    if each listed assumption does, and sampling can refute a constant, never
    prove it) and `not_certified`. A job ends with the status of its verdict.
    `certified_under_assumptions` is never reported as `certified: true`; a
    deployment needs `accept_assumptions: true` for it, and every `/control`
    answer carries the verdict and, for this one, the assumptions' names.

    **Errors** are always `application/problem+json` (RFC 9457) with `type`,
    `title`, `status`, `detail`; a 422 also lists every `problems` entry with
    its JSON pointer `path`.

    **Auth**: bearer tokens. With no token configured the server is open and
    may only listen on loopback (unless `--insecure-no-auth`). With any token
    configured (`CBC_TRANSFER_API_TOKEN`, `CBC_TRANSFER_CONTROL_TOKEN`, or
    their `…_FILE` forms, which read it from a file) every operation but
    `/healthz` and `/readyz` needs one: the API token grants everything, the
    control token the reads (`GET`) and the control queries only. Empty or
    blank tokens stop the server at start-up.

    **Limits**: bodies larger than `CBC_TRANSFER_MAX_BODY_BYTES` get 413; when
    the queue holds `CBC_TRANSFER_MAX_QUEUED_JOBS` jobs, or too many submissions
    are being validated at once, a submission gets 503 with `Retry-After`.
    A job is costed when it is submitted (memory, work per training step and
    per certificate pass, iterations, time limit) and refused with a 422
    naming the limit when it exceeds one of the server's settings
    (`CBC_TRANSFER_MAX_JOB_MEMORY_MIB`, `CBC_TRANSFER_MAX_PASS_MEMORY_MIB`,
    `CBC_TRANSFER_MAX_STEP_WORK`, `CBC_TRANSFER_MAX_PASS_WORK`, `CBC_TRANSFER_MAX_ITERATIONS`,
    `CBC_TRANSFER_MAX_TIME_LIMIT_S`, `CBC_TRANSFER_MAX_CELLS`).
    Requests other than event streams time out with 408 after
    `CBC_TRANSFER_REQUEST_TIMEOUT_S`. Every response carries `x-request-id`
    (the client's, if it sent one).

    **Outages**: while the database is unreachable or its disk is full,
    requests that need it get 503 (`…:database-unavailable`, `…:disk-full`)
    with `Retry-After`, and `/readyz` says not ready; deployment queries keep
    answering from this process's snapshot and say how old it is
    (`snapshot_age_s`, `Snapshot-Age`), unless `CBC_TRANSFER_CONTROL_MAX_AGE_S`
    sets an age past which they get 503 instead.

    **Transport**: answers of 1 KiB or more are gzip-compressed for clients
    that send `Accept-Encoding: gzip` (never event streams; single `/control`
    answers are far smaller). CORS is off unless `CBC_TRANSFER_CORS_ORIGINS`
    lists browser origins (`https://ops.example.com,http://localhost:5173`).
servers:
  - url: http://127.0.0.1:8080
security:
  - bearer: []
tags:
  - name: checks
  - name: jobs
  - name: controllers
  - name: deployments
  - name: operations

paths:
  /v1/checks:
    post:
      tags: [checks]
      operationId: checkJob
      summary: Check a job document without queueing it.
      description: |
        Runs what `cbc-transfer check` runs: validation, the Lipschitz
        constants with their provenance (declared ones are sampled and may be
        refuted), the relevant cells, and the source certificate ((1) on the
        initial set, (2) on the unsafe set, (3) the source condition, next
        states inside the state set). A document that fails any of them gets
        a 422 listing every problem with its JSON pointer: a failed condition
        points at the part of the document it is about (`/initial_set`,
        `/unsafe_set`, `/barrier/condition`, `/state_set`). Bounded by the
        same limits as a job; takes seconds of CPU for a fine source grid
        (the pendulum: ~5 s on 2 cores). At most
        `CBC_TRANSFER_MAX_CONCURRENT_CHECKS` run at once (beyond: 503); a
        check whose client goes away, or that reaches the request timeout, is
        cancelled. Needs the API token.
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/JobDocument" }
            examples:
              dc-motor: { $ref: "#/components/examples/DcMotorJob" }
      responses:
        "200":
          description: The source certificate holds; the report.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/CheckReport" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "408": { $ref: "#/components/responses/Timeout" }
        "413": { $ref: "#/components/responses/PayloadTooLarge" }
        "415": { $ref: "#/components/responses/UnsupportedMediaType" }
        "422":
          description: The document is invalid, a declared constant is refuted, or the source certificate does not hold; `problems` lists every one.
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
              example:
                type: "urn:cbc-transfer:problem:invalid-request"
                title: Unprocessable Entity
                status: 422
                detail: "1 problem: /unsafe_set: (2) B > eta on the unsafe set fails (exact: box QP): verified eta 1.331809e-2 < eta (margin -8.668e-2); 1 of 8 cells fail; worst cell lower [-3.0, -3.0, -3.0, -3.0], upper [3.0, -2.0, 3.0, 3.0] with value 1.331809e-2"
                problems:
                  - path: /unsafe_set
                    message: "(2) B > eta on the unsafe set fails (exact: box QP): verified eta 1.331809e-2 < eta (margin -8.668e-2); 1 of 8 cells fail; worst cell lower [-3.0, -3.0, -3.0, -3.0], upper [3.0, -2.0, 3.0, 3.0] with value 1.331809e-2"
        "503": { $ref: "#/components/responses/Unavailable" }
        "500": { $ref: "#/components/responses/Internal" }
  /v1/jobs:
    post:
      tags: [jobs]
      operationId: submitJob
      summary: Submit a transfer job.
      description: |
        The document is validated completely before it is queued: a 422 lists
        every problem with its JSON path. The source certificate is checked
        by the worker, not here (so this answers fast): a job whose source
        certificate does not hold ends `failed` with its `problems`; use
        `POST /v1/checks` to know before queueing.

        With an `Idempotency-Key`, a retry is safe: the same key with the
        same body (the same JSON value) answers the first job's 202 and
        `Location` (with its status now) and queues nothing; the same key
        with another body is a 422. Keys are kept for
        `CBC_TRANSFER_IDEMPOTENCY_TTL` (default 24 h), and go with their job
        when it is deleted. Needs the API token.
      parameters:
        - name: Idempotency-Key
          in: header
          required: false
          description: A client-chosen key (1–255 visible ASCII characters), e.g. a UUID.
          schema: { type: string, minLength: 1, maxLength: 255, pattern: "^[!-~]+$" }
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/JobDocument" }
            examples:
              dc-motor: { $ref: "#/components/examples/DcMotorJob" }
      responses:
        "202":
          description: Queued.
          headers:
            Location:
              description: The job's URL.
              schema: { type: string }
          content:
            application/json:
              schema: { $ref: "#/components/schemas/JobAccepted" }
              example: { id: 5f0c6a4e-2a43-4a4f-9f8e-2f8a4d2c1b10, status: queued }
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "413": { $ref: "#/components/responses/PayloadTooLarge" }
        "415": { $ref: "#/components/responses/UnsupportedMediaType" }
        "422":
          description: |
            The document is invalid (`problems` lists every problem), or the
            `Idempotency-Key` came before with another body
            (`urn:cbc-transfer:problem:idempotency-key-reused`).
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
              examples:
                invalid:
                  value:
                    type: "urn:cbc-transfer:problem:invalid-request"
                    title: Unprocessable Entity
                    status: 422
                    detail: "1 problem: /eps: must be a finite number > 0"
                    problems:
                      - { path: /eps, message: must be a finite number > 0 }
                key_reused:
                  value:
                    type: "urn:cbc-transfer:problem:idempotency-key-reused"
                    title: Unprocessable Entity
                    status: 422
                    detail: >-
                      the Idempotency-Key header was sent before with another request body (it
                      created job 5f0c…); send a new key for a new job
        "503": { $ref: "#/components/responses/Unavailable" }
        "500": { $ref: "#/components/responses/Internal" }
    get:
      tags: [jobs]
      operationId: listJobs
      summary: List jobs, newest first, a page at a time.
      description: |
        Cursor paging: pass the `next_cursor` of a page as `cursor` to get the
        next (older) page; the last page has no `next_cursor`.
      parameters:
        - name: limit
          in: query
          schema: { type: integer, minimum: 1, maximum: 100, default: 20 }
        - name: cursor
          in: query
          description: The `next_cursor` of the previous page; empty or absent for the first.
          schema: { type: string, pattern: "^[0-9]{0,18}$" }
        - name: status
          in: query
          schema: { $ref: "#/components/schemas/JobStatus" }
      responses:
        "200":
          description: A page of jobs.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/JobList" }
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/jobs/{id}:
    get:
      tags: [jobs]
      operationId: getJob
      summary: A job's status and progress.
      parameters: [{ $ref: "#/components/parameters/JobId" }]
      responses:
        "200":
          description: The job.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Job" }
              example:
                id: 5f0c6a4e-2a43-4a4f-9f8e-2f8a4d2c1b10
                name: "dc motor: R=1, L=0.5 -> R=1.2, L=0.55"
                status: running
                progress:
                  { phase: training, iteration: 1500, max_iterations: 20000, loss: 1.2e-7,
                    E: 6.1e-5, bound: 0.41, eta: 0.35, elapsed_s: 3.2, fraction: 0.075 }
                cancel_requested: false
                attempts: 1
                created_at: "2026-01-01T12:00:00.000Z"
                updated_at: "2026-01-01T12:00:03.200Z"
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
    delete:
      tags: [jobs]
      operationId: deleteJob
      summary: Delete a job and its controllers.
      description: |
        A queued job is cancelled and deleted; a running one is cancelled
        first (its run stops within about a second and stores nothing). The
        job's controllers and idempotency keys go with it, unless a
        deployment names one of its controllers: then 409, and nothing is
        deleted. Needs the API token.
      parameters: [{ $ref: "#/components/parameters/JobId" }]
      responses:
        "204": { description: Deleted. }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/NotFound" }
        "409": { $ref: "#/components/responses/DeletedDeployed" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/jobs/{id}/document:
    get:
      tags: [jobs]
      operationId: getJobDocument
      summary: The job document as it was accepted, with every default filled in.
      description: |
        The same job in meaning as the one posted (submitting it again gives
        the same `job_sha256`), normalised: optional fields appear with their
        defaults. It never changes, so it carries an `ETag` and
        `Cache-Control: immutable`.
      parameters:
        - { $ref: "#/components/parameters/JobId" }
        - { $ref: "#/components/parameters/IfNoneMatch" }
      responses:
        "200":
          description: The job document.
          headers:
            ETag: { $ref: "#/components/headers/ETag" }
            Cache-Control: { $ref: "#/components/headers/CacheControl" }
          content:
            application/json:
              schema: { $ref: "#/components/schemas/JobDocument" }
        "304": { $ref: "#/components/responses/NotModified" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/jobs/{id}/history:
    get:
      tags: [jobs]
      operationId: getJobHistory
      summary: The training history of a job — loss, E and the bound at each certificate check.
      description: |
        While the job runs, the checks up to its last checkpoint; once it has
        a controller, the history stored in its certificate (it outlives the
        job). Empty before the first check, for a job that failed before
        training, and for certificates written by 0.3.0 or older. At most 512 points:
        a longer run keeps every other point.
      parameters:
        - { $ref: "#/components/parameters/JobId" }
      responses:
        "200":
          description: The history.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/JobHistory" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/jobs/{id}/cancel:
    post:
      tags: [jobs]
      operationId: cancelJob
      summary: Cancel a queued or running job.
      description: |
        A queued job is cancelled at once; a running job stops at the
        engine's next cancellation point (within about a second) and then
        shows `cancelled`. Needs the API token.
      parameters: [{ $ref: "#/components/parameters/JobId" }]
      responses:
        "202":
          description: Cancelled, or cancellation requested (`cancel_requested` is true).
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Job" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/NotFound" }
        "409": { $ref: "#/components/responses/Conflict" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/jobs/{id}/events:
    get:
      tags: [jobs]
      operationId: jobEvents
      summary: Server-sent events of a job's progress.
      description: |
        A `progress` event (data: a Job) whenever the job's view changes, and
        a final `end` event (data: the Job in its terminal status) after which
        the stream closes; if the job can no longer be read, an `error` event
        (data: a Problem) ends it instead. The stream also ends, without an
        `end` event, when the server shuts down. No request timeout applies.
      parameters: [{ $ref: "#/components/parameters/JobId" }]
      responses:
        "200":
          description: An event stream.
          content:
            text/event-stream:
              schema:
                description: One server-sent event.
                type: object
                required: [event, data]
                properties:
                  event: { type: string, enum: [progress, end, error] }
                  data:
                    type: string
                    description: A Job as JSON (`progress`, `end`) or a Problem (`error`).
              example: |
                event: progress
                data: {"id":"…","status":"running",…}

                event: end
                data: {"id":"…","status":"certified",…}
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/controllers:
    get:
      tags: [controllers]
      operationId: listControllers
      summary: List controllers, newest first, a page at a time.
      description: |
        Cursor paging as for jobs: pass the `next_cursor` of a page as
        `cursor` to get the next (older) page. `job_id`, `verdict` and the
        creation time (`created_after` ≤ `created_at` < `created_before`, to
        the millisecond) filter.
      parameters:
        - name: limit
          in: query
          schema: { type: integer, minimum: 1, maximum: 100, default: 20 }
        - name: cursor
          in: query
          description: The `next_cursor` of the previous page; empty or absent for the first.
          schema: { type: string, pattern: "^[0-9]{0,18}$" }
        - name: job_id
          in: query
          schema: { type: string }
        - name: verdict
          in: query
          schema: { $ref: "#/components/schemas/Verdict" }
        - name: created_after
          in: query
          description: Controllers created at or after this RFC 3339 time (`Z` or an offset).
          schema: { type: string, format: date-time }
          example: "2026-12-16T00:00:00Z"
        - name: created_before
          in: query
          description: Controllers created strictly before this RFC 3339 time.
          schema: { type: string, format: date-time }
          example: "2026-12-17T00:00:00+01:00"
      responses:
        "200":
          description: A page of controllers.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/ControllerList" }
              example:
                items:
                  - id: 0b7e8a5c-7d0e-4a3b-8e7a-51a1f1f0c0aa
                    job_id: 5f0c6a4e-2a43-4a4f-9f8e-2f8a4d2c1b10
                    certified: true
                    verdict: certified
                    input_dim: 2
                    output_dim: 1
                    state_set: { lower: [-0.7, -0.1], upper: [0.7, 0.1] }
                    controller_sha256: 3f9a0c1d2b4e5f60718293a4b5c6d7e8f90a1b2c3d4e5f60718293a4b5c6d7e8
                    created_at: "2026-01-01T12:00:04.100Z"
                next_cursor: "17"
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/controllers/{id}:
    get:
      tags: [controllers]
      operationId: getController
      summary: A trained controller's summary.
      parameters: [{ $ref: "#/components/parameters/ControllerId" }]
      responses:
        "200":
          description: The controller.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Controller" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
    delete:
      tags: [controllers]
      operationId: deleteController
      summary: Delete a controller no deployment names.
      description: |
        Its job stays (without `controller_id`). While a deployment names
        the controller: 409. Needs the API token.
      parameters: [{ $ref: "#/components/parameters/ControllerId" }]
      responses:
        "204": { description: Deleted. }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/NotFound" }
        "409": { $ref: "#/components/responses/DeletedDeployed" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/controllers/{id}/certificate:
    get:
      tags: [controllers]
      operationId: getCertificate
      summary: The certificate (or the honest failure to certify) of a controller.
      parameters:
        - { $ref: "#/components/parameters/ControllerId" }
        - { $ref: "#/components/parameters/IfNoneMatch" }
      responses:
        "200":
          description: The certificate document.
          headers:
            ETag: { $ref: "#/components/headers/ETag" }
            Cache-Control: { $ref: "#/components/headers/CacheControl" }
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Certificate" }
        "304": { $ref: "#/components/responses/NotModified" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/controllers/{id}/weights:
    get:
      tags: [controllers]
      operationId: getWeights
      summary: The controller's network in the weights format (f64, exact).
      description: |
        The canonical serialisation that the certificate pins, so the `ETag`
        is the certificate's `controller_sha256` (quoted).
      parameters:
        - { $ref: "#/components/parameters/ControllerId" }
        - { $ref: "#/components/parameters/IfNoneMatch" }
      responses:
        "200":
          description: The weights document.
          headers:
            ETag: { $ref: "#/components/headers/ETag" }
            Cache-Control: { $ref: "#/components/headers/CacheControl" }
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Weights" }
        "304": { $ref: "#/components/responses/NotModified" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/controllers/{id}/map:
    get:
      tags: [controllers]
      operationId: getCertificationMap
      summary: Where the final local pass accepted and failed, over two coordinates.
      description: |
        The certificate's `map` field on its own. 404 for a certificate
        written before maps were kept (0.3.0 and older).
      parameters:
        - { $ref: "#/components/parameters/ControllerId" }
        - { $ref: "#/components/parameters/IfNoneMatch" }
      responses:
        "200":
          description: The certification map.
          headers:
            ETag: { $ref: "#/components/headers/ETag" }
            Cache-Control: { $ref: "#/components/headers/CacheControl" }
          content:
            application/json:
              schema: { $ref: "#/components/schemas/CertificationMap" }
        "304": { $ref: "#/components/responses/NotModified" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/controllers/{id}/figures/{name}:
    get:
      tags: [controllers]
      operationId: getFigure
      summary: A figure of the controller as SVG (800 × 640).
      description: |
        `state-set.svg`: X0, Xu and the zero level set of B on the x1–x2 plane
        over the certification map coloured by bound ÷ η, failed boxes and the
        worst box marked; `trajectories.svg`: closed-loop trajectories from X0
        (source under k, target under k, target under k̂); `training.svg`:
        loss, E and the bound against iterations with η. The same figures as
        `cbc-transfer plot` writes.
      parameters:
        - { $ref: "#/components/parameters/ControllerId" }
        - name: name
          in: path
          required: true
          schema: { type: string, enum: [state-set.svg, trajectories.svg, training.svg] }
        - { $ref: "#/components/parameters/IfNoneMatch" }
      responses:
        "200":
          description: The figure.
          headers:
            ETag: { $ref: "#/components/headers/ETag" }
            Cache-Control: { $ref: "#/components/headers/CacheControl" }
          content:
            image/svg+xml:
              schema: { type: string }
        "304": { $ref: "#/components/responses/NotModified" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/controllers/{id}/export:
    get:
      tags: [controllers]
      operationId: exportController
      summary: The controller as C99 source (bit-exact) and its header, or an ONNX model (approximate).
      description: |
        `format=c`: one self-contained C99 file defining
        `int <symbol>(const double x[n], double u[m])` (`cbc_control` unless
        `symbol` says otherwise, so the calling code does not change at a
        redeploy), with the weights as exact hexadecimal literals, the output
        clamp, and the state set X and the input set Û as constants
        (`<symbol>_x_lower`, `_x_upper`, `_u_lower`, `_u_upper`). It returns 0
        and sets `u` for a state in X; for a state with a NaN or infinite
        coordinate it returns `<SYMBOL>_NOT_FINITE` (2), for another state
        outside X `<SYMBOL>_OUTSIDE_X` (1), and leaves `u` untouched. No
        allocation, no library calls. Compiled as the file says (no FMA
        contraction, no `-ffast-math`, `FLT_EVAL_METHOD == 0`), it computes
        exactly what `/control` answers, to the last bit: this is the
        certified function. `format=h`: the header to include (the entry
        point, the dimensions `<SYMBOL>_X_DIM`/`_U_DIM`, the constants and
        the return codes).

        `format=onnx`: an ONNX model (IR 8, opset 17) in double precision:
        `Gemm` and `Relu` per layer, then `Clip` (or `Max`/`Min` when the
        outputs have different bounds); input `x` of shape `[batch, n]`,
        output `u` of shape `[batch, m]`; its metadata carries the sha256s,
        the verdict, the assumptions, `state_set` and `input_set` (JSON). An
        approximation: runtimes may sum in another order or fuse
        multiply-adds, so outputs can differ from `/control` in the last bits
        (the tests bound the difference by 1e-12 relative to the magnitude of
        the sums).

        Every file opens with the sha256s of the job and the weights, the
        verdict and its assumptions. A controller that is not `certified` is
        exported only with `allow_uncertified=true` (409 otherwise), and its
        file then says so in its first line (ONNX: metadata `warning`).
      parameters:
        - { $ref: "#/components/parameters/ControllerId" }
        - name: format
          in: query
          required: true
          schema: { type: string, enum: [c, h, onnx] }
        - name: symbol
          in: query
          required: false
          description: The entry point's name, a C identifier (default `cbc_control`).
          schema: { type: string, pattern: "^[A-Za-z][A-Za-z0-9_]{0,39}$", default: cbc_control }
        - name: allow_uncertified
          in: query
          required: false
          schema: { type: boolean, default: false }
        - { $ref: "#/components/parameters/IfNoneMatch" }
      responses:
        "200":
          description: The exported file, as an attachment named `<symbol>.c`, `.h` or `.onnx`.
          headers:
            ETag: { $ref: "#/components/headers/ETag" }
            Cache-Control: { $ref: "#/components/headers/CacheControl" }
            Content-Disposition:
              schema: { type: string, example: 'attachment; filename="cbc_control.c"' }
          content:
            text/x-c:
              schema: { type: string }
            application/octet-stream:
              schema: { type: string, contentMediaType: application/octet-stream }
        "304": { $ref: "#/components/responses/NotModified" }
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "409":
          description: The controller is not `certified` and `allow_uncertified` is not set.
          content:
            application/problem+json:
              schema: { $ref: "#/components/schemas/Problem" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/controllers/{id}/control:
    post:
      tags: [controllers]
      operationId: controlController
      summary: Evaluate a controller at one state or a batch of states.
      description: |
        Every state must have the controller's dimension and lie in the job's
        state set X (the certificate says nothing outside it): otherwise 422
        listing the offending states. At most 10000 states per query. A
        controller whose stored weights do not fit its job (dimensions, an
        output clamp outside the target's input set) is never served: 422
        naming the weights field.
      parameters: [{ $ref: "#/components/parameters/ControllerId" }]
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/ControlRequest" }
            examples:
              single: { value: { x: [0.1, -0.02] } }
              batch: { value: { xs: [[0.1, -0.02], [0.0, 0.0]] } }
      responses:
        "200": { $ref: "#/components/responses/Control" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "413": { $ref: "#/components/responses/PayloadTooLarge" }
        "415": { $ref: "#/components/responses/UnsupportedMediaType" }
        "422": { $ref: "#/components/responses/Unprocessable" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/deployments:
    get:
      tags: [deployments]
      operationId: listDeployments
      summary: All deployments, by name.
      responses:
        "200":
          description: The deployments.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/DeploymentList" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/deployments/{name}:
    get:
      tags: [deployments]
      operationId: getDeployment
      summary: Which controller a name serves.
      description: |
        The `ETag` is the deployment's revision, quoted: send it back as
        `If-Match` to change the deployment only if nobody else has.
      parameters: [{ $ref: "#/components/parameters/DeploymentName" }]
      responses:
        "200":
          description: The deployment.
          headers:
            ETag: { $ref: "#/components/headers/DeploymentETag" }
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Deployment" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
    put:
      tags: [deployments]
      operationId: putDeployment
      summary: Point a name at a certified controller (atomic swap).
      description: |
        An existing (404 otherwise) controller can be deployed when it is
        `certified`; a `not_certified` one never (409). A controller
        `certified_under_assumptions` only with `accept_assumptions: true` in
        the body: without it the answer is a 409 whose `assumptions` lists what
        the verdict rests on. A name is bound to the plant it drives (see
        `plant`): a controller made for another plant is refused (409 of type
        `other-plant`, naming both) unless the body says `rebind: true`, which
        binds the name to the new plant and is recorded as `rebind`. An
        undeployed name keeps its plant. Control queries through the name see
        either the old or the new controller, never a mix. `revision` counts
        the changes. Every change is kept in the name's history. With
        `If-Match` the change is made only if it names the current revision
        (412 otherwise; `*` only needs the deployment to exist). 201 when the
        name served nothing before. Needs the API token.
      parameters:
        - { $ref: "#/components/parameters/DeploymentName" }
        - { $ref: "#/components/parameters/IfMatch" }
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/DeploymentRequest" }
            examples:
              certified: { value: { controller_id: 0b7e8a5c-7d0e-4a3b-8e7a-51a1f1f0c0aa } }
              under_assumptions:
                value: { controller_id: 7c1d2e3f-4a5b-4c6d-8e7f-9a0b1c2d3e4f, accept_assumptions: true }
              rebind:
                value: { controller_id: 3e9a6b1d-2c4f-4e8a-9b7c-5d6e7f8a9b0c, rebind: true }
      responses:
        "200":
          description: Swapped.
          headers:
            ETag: { $ref: "#/components/headers/DeploymentETag" }
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Deployment" }
        "201":
          description: Created.
          headers:
            ETag: { $ref: "#/components/headers/DeploymentETag" }
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Deployment" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/NotFound" }
        "409": { $ref: "#/components/responses/DeployConflict" }
        "412": { $ref: "#/components/responses/PreconditionFailed" }
        "413": { $ref: "#/components/responses/PayloadTooLarge" }
        "415": { $ref: "#/components/responses/UnsupportedMediaType" }
        "422": { $ref: "#/components/responses/Unprocessable" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
    delete:
      tags: [deployments]
      operationId: deleteDeployment
      summary: Undeploy a name.
      description: |
        The name answers no control queries any more (404), and is no longer
        listed. Its history stays (the change is recorded as `undeploy`) and
        so does its plant: deploying under it again needs `rebind: true` for
        a controller made for another plant. The controller it served can
        then be deleted, or expire with its job. `If-Match` with the current
        revision is required (428 without it, 412 when it is not the current
        one), so that a change made meanwhile is not undone unseen. Needs the
        API token.
      parameters:
        - { $ref: "#/components/parameters/DeploymentName" }
        - name: If-Match
          in: header
          required: true
          description: The deployment's `ETag` (its revision, quoted) as last seen, or `*`.
          schema: { type: string, example: '"3"' }
      responses:
        "200":
          description: Undeployed; the change as the history records it.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/DeploymentChange" }
              example:
                revision: 4
                action: undeploy
                from_controller_id: 0b7e8a5c-7d0e-4a3b-8e7a-51a1f1f0c0aa
                to_controller_id: null
                plant: sha256:5d41402abc4b2a76b9719d911017c592ae3f1c8d4e5f60718293a4b5c6d7e8f9
                plant_label: dc-motor
                changed_by: api
                changed_at: "2026-01-02T10:00:00.000Z"
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/NotFound" }
        "412": { $ref: "#/components/responses/PreconditionFailed" }
        "428": { $ref: "#/components/responses/PreconditionRequired" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/deployments/{name}/history:
    get:
      tags: [deployments]
      operationId: getDeploymentHistory
      summary: Every change of a name, newest first, a page at a time.
      description: |
        One entry per revision: what it deployed (`to_controller_id`, null
        for an undeploy), what it replaced (`from_controller_id`, null when
        it created the name), `deploy`, `rebind`, `rollback` or `undeploy`,
        the plant the name drives after it, who (`api` for the API token,
        `anonymous` on a server without tokens), when, and the request's
        `x-request-id`. An undeployed name keeps its history.
        Revisions made before the history was kept appear once, as
        `recorded`. Cursor paging as for jobs: the `next_cursor` of a page,
        passed as `cursor`, gives the next (older) page.
      parameters:
        - { $ref: "#/components/parameters/DeploymentName" }
        - name: limit
          in: query
          schema: { type: integer, minimum: 1, maximum: 100, default: 20 }
        - name: cursor
          in: query
          description: The `next_cursor` of the previous page; empty or absent for the first.
          schema: { type: string, pattern: "^[0-9]{0,18}$" }
      responses:
        "200":
          description: A page of the name's changes.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/DeploymentHistory" }
              example:
                items:
                  - revision: 3
                    action: rollback
                    from_controller_id: 7c1d2e3f-4a5b-4c6d-8e7f-9a0b1c2d3e4f
                    to_controller_id: 0b7e8a5c-7d0e-4a3b-8e7a-51a1f1f0c0aa
                    changed_by: api
                    request_id: 1b4cf1c2-8a0e-4d7b-9a55-0d1c8e3f2a10
                    changed_at: "2026-01-02T09:30:00.000Z"
                  - revision: 2
                    action: deploy
                    from_controller_id: 0b7e8a5c-7d0e-4a3b-8e7a-51a1f1f0c0aa
                    to_controller_id: 7c1d2e3f-4a5b-4c6d-8e7f-9a0b1c2d3e4f
                    changed_by: api
                    changed_at: "2026-01-02T09:00:00.000Z"
                next_cursor: "2"
        "400": { $ref: "#/components/responses/BadRequest" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/deployments/{name}/rollback:
    post:
      tags: [deployments]
      operationId: rollbackDeployment
      summary: Point a name back at the controller its current revision replaced.
      description: |
        One call: the name serves again what it served before its latest
        change, as a new revision (recorded in the history as `rollback`).
        A second rollback undoes the first. No consent is asked again: the
        controller was deployable when it was first deployed, and a
        controller never changes. 409 when the current revision replaced
        nothing (it created the name, or predates the history), the earlier
        controller has been deleted, or it was made for another plant than
        the name drives now (the change rebound the name: `other-plant`;
        deploy it with `rebind: true` if that is meant); 404 for a name that
        is not deployed; `If-Match` as for `PUT`. Needs the API token.
      parameters:
        - { $ref: "#/components/parameters/DeploymentName" }
        - { $ref: "#/components/parameters/IfMatch" }
      responses:
        "200":
          description: Rolled back.
          headers:
            ETag: { $ref: "#/components/headers/DeploymentETag" }
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Deployment" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "403": { $ref: "#/components/responses/Forbidden" }
        "404": { $ref: "#/components/responses/NotFound" }
        "409": { $ref: "#/components/responses/Conflict" }
        "412": { $ref: "#/components/responses/PreconditionFailed" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /v1/deployments/{name}/control:
    post:
      tags: [deployments]
      operationId: controlDeployment
      summary: Evaluate the controller currently deployed under a name.
      parameters: [{ $ref: "#/components/parameters/DeploymentName" }]
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/ControlRequest" }
      description: |
        With a shared (Postgres) database, a deployment changed through any
        process is served here within 5 s (usually milliseconds, by
        notification); a process that has not read the deployments for 5 s
        answers 503 instead of a controller that may have been replaced.
      responses:
        "200": { $ref: "#/components/responses/Control" }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "404": { $ref: "#/components/responses/NotFound" }
        "413": { $ref: "#/components/responses/PayloadTooLarge" }
        "415": { $ref: "#/components/responses/UnsupportedMediaType" }
        "422": { $ref: "#/components/responses/Unprocessable" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /healthz:
    get:
      tags: [operations]
      operationId: healthz
      summary: Liveness (the process answers).
      security: []
      responses:
        "200":
          description: Alive.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Health" }
  /readyz:
    get:
      tags: [operations]
      operationId: readyz
      summary: Readiness (database reachable, migrations applied, workers alive; on Postgres, a deployment snapshot read at most 2 s ago, read again by the probe if older).
      security: []
      responses:
        "200":
          description: Ready.
          content:
            application/json:
              schema: { $ref: "#/components/schemas/Readiness" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /metrics:
    get:
      tags: [operations]
      operationId: metrics
      summary: Prometheus metrics (text exposition format).
      description: |
        `cbc_jobs{status}`, `cbc_queue_depth`, `cbc_jobs_submitted_total`,
        `cbc_jobs_finished_total{status}`, `cbc_training_iterations_total`,
        `cbc_certification_cells_total{kind}`, `cbc_control_requests_total{status}`,
        `cbc_control_request_duration_seconds` (histogram), `cbc_workers_alive`,
        `cbc_build_info{version}`. Every request: `cbc_http_requests_total` and
        `cbc_http_request_duration_seconds` (histogram), labelled `route` (the
        route template such as `/v1/jobs/{id}`, never the raw path; `unmatched`
        when no route matched), `method` and `status`. Workers:
        `cbc_job_queue_wait_seconds` (submission to first claim) and
        `cbc_job_run_duration_seconds{outcome}` (claim to the end of the run;
        the outcome is the job's status, or `handed_back` / `lost_lease`),
        histograms both; simulated targets: `cbc_simulator_calls_total`,
        `cbc_simulator_retries_total`, `cbc_simulator_states_total`,
        `cbc_simulator_wait_milliseconds_total`, added as each run ends.
        A read: needs a token when tokens are set.
      responses:
        "200":
          description: Metrics.
          content:
            text/plain:
              schema: { type: string }
        "401": { $ref: "#/components/responses/Unauthorized" }
        "500": { $ref: "#/components/responses/Internal" }
        "503": { $ref: "#/components/responses/Unavailable" }
  /openapi.yaml:
    get:
      tags: [operations]
      operationId: openapi
      summary: This contract, as the running binary was built with it.
      security: []
      responses:
        "200":
          description: The OpenAPI document.
          content:
            application/yaml:
              schema:
                type: object
                required: [openapi, info, paths, components]
                properties:
                  openapi: { type: string, const: 3.1.0 }

components:
  securitySchemes:
    bearer:
      type: http
      scheme: bearer

  parameters:
    JobId:
      name: id
      in: path
      required: true
      schema: { type: string }
    ControllerId:
      name: id
      in: path
      required: true
      schema: { type: string }
    IfNoneMatch:
      name: If-None-Match
      in: header
      required: false
      description: An `ETag` from an earlier response; a match answers 304.
      schema: { type: string }
    IfMatch:
      name: If-Match
      in: header
      required: false
      description: >-
        The deployment's `ETag` (its revision, quoted) as last seen, or `*`;
        the change is made only if it still matches (412 otherwise).
      schema: { type: string, example: '"3"' }
    DeploymentName:
      name: name
      in: path
      required: true
      schema: { type: string, pattern: "^[A-Za-z0-9._-]{1,64}$" }

  headers:
    DeploymentETag:
      description: The deployment's revision, quoted; send it as `If-Match` to change it safely.
      schema: { type: string, example: '"3"' }
    ETag:
      description: The sha256 of the body, quoted. Send it back in `If-None-Match` to get 304.
      schema: { type: string, example: '"9c1f…"' }
    CacheControl:
      description: What is under a controller's URL never changes.
      schema: { type: string, example: "max-age=31536000, immutable" }

  responses:
    NotModified:
      description: The client's copy (named by `If-None-Match`) is current; no body.
      headers:
        ETag: { $ref: "#/components/headers/ETag" }
        Cache-Control: { $ref: "#/components/headers/CacheControl" }
    Control:
      description: The control input(s), in the target's input set.
      headers:
        Snapshot-Age:
          description: >-
            Answers through a deployment only: seconds since this process
            last read the deployments completely, as `snapshot_age_s`.
          schema: { type: number, minimum: 0 }
      content:
        application/json:
          schema: { $ref: "#/components/schemas/ControlResponse" }
          examples:
            single:
              value: { u: [-0.83], certified: true, verdict: certified,
                       controller_id: 0b7e8a5c-7d0e-4a3b-8e7a-51a1f1f0c0aa }
            under_assumptions:
              value: { u: [0.12], certified: false, verdict: certified_under_assumptions,
                       assumptions: [L_B_hull], controller_id: 7c1d2e3f-4a5b-4c6d-8e7f-9a0b1c2d3e4f }
    BadRequest:
      description: Malformed query parameters.
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
    Forbidden:
      description: >-
        A valid token that does not grant this route: the control token may read and
        query controllers, never change anything.
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
    Unauthorized:
      description: No valid bearer token for this route.
      headers:
        WWW-Authenticate:
          schema: { type: string, example: 'Bearer realm="cbc-transfer"' }
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
    NotFound:
      description: No such resource.
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
          example:
            { type: "urn:cbc-transfer:problem:not-found", title: Not Found, status: 404,
              detail: job 5f0c6a4e-2a43-4a4f-9f8e-2f8a4d2c1b10 does not exist }
    Conflict:
      description: The resource is in a state that does not allow this.
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
          example:
            { type: "urn:cbc-transfer:problem:conflict", title: Conflict, status: 409,
              detail: job 5f0c… has already ended (certified); there is nothing to cancel }
    DeployConflict:
      description: |
        The controller is `not_certified` (never deployable),
        `certified_under_assumptions` and the request did not set
        `accept_assumptions: true` (then `assumptions` lists them), or made
        for another plant than the name drives and the request did not set
        `rebind: true` (type `other-plant`; the detail names both).
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
          examples:
            not_certified:
              value:
                { type: "urn:cbc-transfer:problem:conflict", title: Conflict, status: 409,
                  detail: controller 0b7e… is not certified; only certified controllers can be deployed }
            under_assumptions:
              value:
                type: "urn:cbc-transfer:problem:assumptions-not-accepted"
                title: Conflict
                status: 409
                detail: >-
                  controller 7c1d… is certified only under assumptions (L_B_hull = 1 declared at
                  /barrier/lipschitz); deploy it with "accept_assumptions": true to accept them
                assumptions:
                  - constant: L_B_hull
                    path: /barrier/lipschitz
                    value: 1.0
                    evidence: { pairs: 20000, max_quotient: 0.99998, witness: [[0.51], [-0.49]] }
            other_plant:
              value:
                type: "urn:cbc-transfer:problem:other-plant"
                title: Conflict
                status: 409
                detail: >-
                  deployment motor-1 drives the target of job "dc-motor" (sha256:5d41402abc4b…),
                  but controller 3e9a… was made for the target of job "pendulum"
                  (sha256:9f86d081884c…); deploy it with "rebind": true to bind the name to that
                  plant (the history records it)
    PreconditionRequired:
      description: The change must name the revision it replaces in `If-Match`.
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
          example:
            { type: "urn:cbc-transfer:problem:precondition-required", title: Precondition Required,
              status: 428, detail: 'undeploying motor-1 needs If-Match with the revision it undeploys (its ETag, now "4"), so that a change made meanwhile is not undone unseen' }
    PreconditionFailed:
      description: "`If-Match` does not name the deployment's current revision (or it does not exist)."
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
          example:
            { type: "urn:cbc-transfer:problem:precondition-failed", title: Precondition Failed,
              status: 412, detail: 'If-Match does not name the current revision of deployment motor-1, which is "4"' }
    DeletedDeployed:
      description: A deployment names the controller (or one of the job's controllers); nothing was deleted.
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
          example:
            { type: "urn:cbc-transfer:problem:conflict", title: Conflict, status: 409,
              detail: "controller 0b7e… is not deleted: its controller is deployed (prod); deploy another controller under that name or undeploy it first" }
    Timeout:
      description: The request took longer than `CBC_TRANSFER_REQUEST_TIMEOUT_S` (a check is cancelled then).
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
    PayloadTooLarge:
      description: The body exceeds `CBC_TRANSFER_MAX_BODY_BYTES`.
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
    UnsupportedMediaType:
      description: The body is not declared as JSON.
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
    Unprocessable:
      description: Malformed JSON, a wrong shape, or invalid values; `problems` lists them all.
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
          example:
            type: "urn:cbc-transfer:problem:invalid-request"
            title: Unprocessable Entity
            status: 422
            detail: "2 problems: /eps: must be a finite number > 0; /barrier/eta: must be > 0"
            problems:
              - { path: /eps, message: must be a finite number > 0 }
              - { path: /barrier/eta, message: must be > 0 }
    Unavailable:
      description: >-
        Overloaded (queue full, too many submissions), not ready, the database
        unreachable (`type` `…:database-unavailable`) or its disk full
        (`…:disk-full`: nothing was written, what is stored is intact), or
        (deployment queries, only where `CBC_TRANSFER_CONTROL_MAX_AGE_S` is
        set) a snapshot of the deployments older than that. Retry after
        `Retry-After` seconds.
      headers:
        Retry-After:
          schema: { type: integer }
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }
    Internal:
      description: A server failure (details in the server's log).
      content:
        application/problem+json:
          schema: { $ref: "#/components/schemas/Problem" }

  examples:
    DcMotorJob:
      summary: The paper's DC motor case study.
      value:
        name: "dc motor: R=1, L=0.5 -> R=1.2, L=0.55"
        state_set: { lower: [-0.7, -0.1], upper: [0.7, 0.1] }
        initial_set: { boxes: [{ lower: [-0.005, -0.05], upper: [0.005, 0.05] }] }
        unsafe_set: { boxes: [{ lower: [0.5, 0.06], upper: [0.7, 0.1] }] }
        source:
          dynamics:
            expressions: ["x1 + tau*(-R/L*x1 - K/L*x2 + u1/L)", "x2 + tau*(K/J*x1 - b/J*x2)"]
            params: { tau: 0.01, R: 1.0, L: 0.5, J: 0.05, b: 1.0, K: 0.01 }
          input_set: { lower: [-1.0], upper: [1.0] }
          controller: { linear: { gain: [[-8.999999850439867, -0.09411190649127962]] } }
        target:
          dynamics:
            expressions: ["x1 + tau*(-R/L*x1 - K/L*x2 + u1/L)", "x2 + tau*(K/J*x1 - b/J*x2)"]
            params: { tau: 0.01, R: 1.2, L: 0.55, J: 0.05, b: 1.0, K: 0.01 }
          input_set: { lower: [-1.0], upper: [1.0] }
        barrier:
          quadratic:
            P: [[96.41269283999365, -7.081654953600379e-05], [-7.081654953600379e-05, 100.37709439968405]]
            r: 1.0
          eta: 0.35
          condition: invariance
        eps: 0.0004

  schemas:
    # ----- the job document (docs/design.md §2) ---------------------------------
    JobDocument:
      description: >-
        The job. The schema says every rule JSON Schema can say (every "exactly one of"
        as a `oneOf`, no unknown field, ranges, enums, lengths); a document it admits may
        still be refused (422, each problem at its path) for a relation between fields
        or to the server, which the parts' descriptions name: sizes that must agree with
        the state's and inputs' dimensions (boxes, matrices, networks, expressions, the
        barrier's centre, the figures' axes and labels), `lower ≤ upper` in a box or an
        interval, expressions that parse in the declared names, `X0` inside `X` and
        apart from `Xu`, a simulated target's declared Lipschitz constants and `local`
        method (and no robustness search), a positive definite `P`, and the server's
        limits (cells, work, memory) and allowed simulator origins.
      type: object
      additionalProperties: false
      required: [name, state_set, initial_set, unsafe_set, source, target, barrier, eps]
      properties:
        name:
          type: string
          minLength: 1
          maxLength: 200
          pattern: '\S'
          description: Not blank (at least one character that is not white space).
        system:
          type: string
          pattern: "^[A-Za-z0-9][A-Za-z0-9._:/-]{0,99}$"
          description: >-
            The name of the target system (the plant) the controller is made for. A
            deployment name is bound to the plant of the first controller deployed under
            it: this name when declared, else a fingerprint of `target` and `state_set`
            (so a change of either, even a declared constant or a simulator URL, makes
            another plant). Declare it to keep one plant across such changes.
          example: lab/dc-motor-7
        state_set:
          $ref: "#/components/schemas/Box"
          description: The state set X.
        initial_set: { $ref: "#/components/schemas/BoxUnion" }
        unsafe_set: { $ref: "#/components/schemas/UnsafeSet" }
        source: { $ref: "#/components/schemas/Source" }
        target: { $ref: "#/components/schemas/Target" }
        barrier: { $ref: "#/components/schemas/Barrier" }
        eps:
          type: number
          exclusiveMinimum: 0
          description: Grid step ε; cells per dimension are ceil(width/ε).
        source_check:
          type: object
          additionalProperties: false
          required: [eps]
          description: "Grid of the source-certificate check. Default: the job's `eps`."
          properties:
            eps: { type: number, exclusiveMinimum: 0 }
        network:
          type: object
          additionalProperties: false
          default: { hidden: [64, 64] }
          properties:
            hidden:
              type: array
              minItems: 1
              maxItems: 64
              items: { type: integer, minimum: 1, maximum: 4096 }
              default: [64, 64]
              description: |
                Widths of the hidden ReLU layers. The network's cost must fit
                the server's limits: about 320 bytes per weight plus one
                mini-batch's activations within `CBC_TRANSFER_MAX_JOB_MEMORY_MIB`
                (default 2048), `(3 × weights + 20000) × batch_size` multiply-adds
                per training step within `CBC_TRANSFER_MAX_STEP_WORK` (default 5e9),
                and ε cells × weights within `CBC_TRANSFER_MAX_PASS_WORK`
                (default 1e13); otherwise 422.
        training:
          type: object
          additionalProperties: false
          properties:
            max_iterations:
              type: integer
              minimum: 1
              maximum: 10000000
              default: 20000
              description: At most `CBC_TRANSFER_MAX_ITERATIONS` (default 10 000 000).
            learning_rate: { type: number, exclusiveMinimum: 0, default: 0.001 }
            batch_size: { type: integer, minimum: 1, maximum: 1048576, default: 1024 }
            seed: { type: integer, minimum: 0, maximum: 18446744073709551615, default: 0 }
            check_every:
              type: integer
              minimum: 1
              maximum: 18446744073709551615
              default: 500
              description: Iterations between certificate checks (and checkpoints).
            time_limit_s:
              type: number
              exclusiveMinimum: 0
              maximum: 86400
              default: 600
              description: At most `CBC_TRANSFER_MAX_TIME_LIMIT_S` (default 86 400).
            warm_start:
              type: string
              enum: [affine, none]
              default: affine
              description: |
                `affine`: the network starts as the least-squares affine
                controller (carried by units that stay active on the whole
                state box) and is checked before the first step; `none`: the
                seeded random start alone. For a family the fit is over drawn
                members (docs/design.md §9.2).
            family_loss:
              type: string
              enum: [mean, worst]
              default: mean
              description: |
                For a target family (docs/design.md §9.2): `mean`, each batch element
                under its own drawn member (a corner of Θ half the time), the paper's
                MSE over them; `worst`, each element under up to nine members, the
                MSE of the worst one. No effect for one plant; absent from the
                normalised document at its default.
        certification:
          type: object
          additionalProperties: false
          properties:
            method:
              type: string
              enum: [paper, mismatch, local]
              default: local
              description: Which of the three sound bounds decides (all are reported).
            max_depth:
              type: integer
              minimum: 0
              maximum: 12
              default: 4
              description: >-
                Refinement below cell size in the local pass: a failing cell may be
                bisected max_depth·n times (n the state dimension), always along the
                dimension that contributes most to its bound — the resolution of
                max_depth rounds of splitting every dimension.
            robustness:
              type: boolean
              default: false
              description: >-
                Search the largest scale s of the family's tolerances (θ₀ + s·(Θ − θ₀),
                s·W) for which the same controller certifies, by bisection over at most
                five full passes (docs/design.md §9.4); reported in the certificate's
                `family.robustness`. Needs a family (an interval or a disturbance) of
                known plants. Absent from the normalised document when false.
        figures:
          type: object
          additionalProperties: false
          description: >-
            How the pictures show the state. The certification map (in the
            certificate) and the figures are drawn over `axes`; for more than two
            states each map pixel is the maximum over the other coordinates, and the
            level set and trajectories are a slice through the centre of the first
            box of X0. Absent from the normalised document (and its hash) when empty.
          properties:
            axes:
              type: array
              items: { type: string, pattern: '^x[1-9][0-9]*$' }
              minItems: 2
              maxItems: 2
              uniqueItems: true
              default: [x1, x2]
              description: Two distinct state variables; needs at least two states.
            labels:
              type: array
              items:
                type: string
                minLength: 1
                maxLength: 24
                # Printable: no control character (Unicode Cc), not blank.
                pattern: '^[^\x00-\x1f\x7f-\x9f]*[^\s\x00-\x1f\x7f-\x9f][^\x00-\x1f\x7f-\x9f]*$'
              description: >-
                One name per state coordinate for the axes (default x1 … xn): as many
                as the state has coordinates.
          example: { axes: [x1, x3], labels: [px, py, vx, vy] }
    Box:
      description: >-
        A box `[lower, upper]`. Beyond what the schema says, the validator requires
        (and a 422 names) what JSON Schema cannot compare: `lower` and `upper` of one
        length, `lower[i] ≤ upper[i]`, and every box of a job of the state's dimension
        (the inputs' for `input_set`).
      type: object
      additionalProperties: false
      required: [lower, upper]
      properties:
        lower: { type: array, items: { type: number }, minItems: 1 }
        upper: { type: array, items: { type: number }, minItems: 1 }
    BoxUnion:
      type: object
      additionalProperties: false
      required: [boxes]
      properties:
        boxes: { type: array, items: { $ref: "#/components/schemas/Box" }, minItems: 1 }
    UnsafeSet:
      description: Exactly one of a union of boxes, or X minus the interior of a box (`outside`).
      type: object
      additionalProperties: false
      properties:
        boxes: { type: array, items: { $ref: "#/components/schemas/Box" }, minItems: 1 }
        outside: { $ref: "#/components/schemas/Box" }
      oneOf:
        - required: [boxes]
        - required: [outside]
    Simulator:
      description: A black-box system behind HTTP (see TargetDynamics for the protocol).
      type: object
      additionalProperties: false
      required: [url]
      properties:
        url:
          type: string
          pattern: '^[Hh][Tt][Tt][Pp][Ss]?://([^/?#@:\[\]]+|\[[0-9A-Fa-f:.]+\])(:([0-9]{1,4}|[0-5][0-9]{4}|6[0-4][0-9]{3}|65[0-4][0-9]{2}|655[0-2][0-9]|6553[0-5]))?([/?#].*)?$'
          description: >-
            Absolute http:// or https:// url with a host; its origin must be one
            the server's CBC_TRANSFER_SIMULATORS lists (a setting, so a 422 the
            schema cannot foresee).
        max_batch: { type: integer, minimum: 1, maximum: 1048576, default: 4096 }
        timeout_s: { type: number, exclusiveMinimum: 0, maximum: 3600, default: 30 }
        concurrency:
          type: integer
          minimum: 1
          maximum: 64
          default: 4
          description: Calls in flight at a time for this job.
    SourceDynamics:
      description: |
        Exactly one of `expressions` (one per state, in `x1..xn`, `u1..um` and
        the named `params`; numbers, `pi`, `+ - * / ^`, unary minus,
        parentheses, `sin cos tan exp log sqrt abs tanh atan min max`) or
        `linear` (`x+ = A x + B u`, A n×n, B n×m). The source is the one system
        its certificate holds for: numbers only, no intervals. Or `simulator`
        (the protocol of TargetDynamics): its `lipschitz.x` and `.u` must then
        be declared (assumptions, sampled and refutable), POST /v1/checks checks
        condition (3) on the source-check grid through it, and a job with one is
        not yet accepted by POST /v1/jobs (422 at /source/dynamics/simulator).
        What the schema cannot say is checked by the validator (a 422 names it):
        each expression parses and uses only the state's and inputs' variables
        and the declared params (a param may not be named like a variable, a
        function or `pi`), and their count and the matrices' shapes agree with
        the state's and inputs' dimensions.
      type: object
      additionalProperties: false
      properties:
        simulator: { $ref: "#/components/schemas/Simulator" }
        expressions: { type: array, items: { type: string }, minItems: 1 }
        params:
          type: object
          description: Named constants of the expressions.
          additionalProperties: { type: number }
          default: {}
        linear:
          type: object
          additionalProperties: false
          required: [A, B]
          properties:
            A: { $ref: "#/components/schemas/Matrix" }
            B: { $ref: "#/components/schemas/Matrix" }
      oneOf:
        - required: [expressions]
          not: { anyOf: [{ required: [linear] }, { required: [simulator] }] }
        - required: [linear]
          not: { anyOf: [{ required: [expressions] }, { required: [simulator] }] }
          properties: { params: { maxProperties: 0 } }
        - required: [simulator]
          not: { anyOf: [{ required: [expressions] }, { required: [linear] }] }
          properties: { params: { maxProperties: 0 } }
    TargetDynamics:
      description: |
        Exactly one of `expressions` (one per state, in `x1..xn`, `u1..um` and
        the named `params`; numbers, `pi`, `+ - * / ^`, unary minus,
        parentheses, `sin cos tan exp log sqrt abs tanh atan min max`) or
        `linear` (`x+ = A x + B u`), or `simulator`: a
        black box the service POSTs `{"x": [[...]], "u": [[...]]}` to and that
        answers 200 `{"next": [[...]]}`, one row per state in order. Failed
        calls (status, shape, non-finite number, timeout) are retried with
        backoff a bounded number of times, then the job fails naming the call
        (and, for a non-finite number, the state and input it answered; a
        bare `NaN` or `Infinity` token, as Python writes one, counts as such).
        The service calls only origins listed in its setting
        CBC_TRANSFER_SIMULATORS (any other is a 422). A simulated system needs
        its `lipschitz.x` and `.u` declared (they are assumptions, sampled
        through the simulator and refuted with a witness pair: the verdict is
        never plain certified); a simulated target needs the `local` method.
        What the schema cannot say is checked by the validator as for the source
        (expressions that parse in the declared names, counts and shapes that
        agree with the dimensions, an interval's lower ≤ upper); `params` go
        with `expressions` only.
      type: object
      additionalProperties: false
      properties:
        simulator: { $ref: "#/components/schemas/Simulator" }
        expressions: { type: array, items: { type: string }, minItems: 1 }
        params:
          type: object
          description: >-
            Named constants of the expressions. In the target a value may be an
            interval `[lower, upper]` (lower ≤ upper, both finite; equal ends are the
            number): the target is then the family of every plant with its
            parameters in those intervals, and a certificate holds for every member
            (docs/design.md §9). An interval in the source is a problem at its path.
          additionalProperties: { $ref: "#/components/schemas/ParamValue" }
          default: {}
          example: { tau: 0.01, R: [1.14, 1.26], L: [0.52, 0.58], J: 0.05, b: 1.0, K: 0.01 }
        linear:
          type: object
          additionalProperties: false
          required: [A, B]
          description: >-
            `x+ = A x + B u`; in the target an entry may be an interval `[lower, upper]`
            (a family of plants, as for `params`).
          properties:
            A: { $ref: "#/components/schemas/ParamMatrix" }
            B: { $ref: "#/components/schemas/ParamMatrix" }
      oneOf:
        - required: [expressions]
          not: { anyOf: [{ required: [linear] }, { required: [simulator] }] }
        - required: [linear]
          not: { anyOf: [{ required: [expressions] }, { required: [simulator] }] }
          properties: { params: { maxProperties: 0 } }
        - required: [simulator]
          not: { anyOf: [{ required: [expressions] }, { required: [linear] }] }
          properties: { params: { maxProperties: 0 } }
    ParamValue:
      description: A number, or (in the target) an interval `[lower, upper]`.
      oneOf:
        - type: number
        - type: array
          items: { type: number }
          minItems: 2
          maxItems: 2
    ParamMatrix:
      type: array
      items: { type: array, items: { $ref: "#/components/schemas/ParamValue" } }
    Matrix:
      type: array
      items: { type: array, items: { type: number } }
    SystemLipschitz:
      description: >-
        Declared Lipschitz constants (∞-norm), checked by sampling over the whole domain. A
        derived constant is always used where one exists (a smaller declaration is only a
        warning); a declaration is used only where none can be derived, and the verdict is then
        certified_under_assumptions.
      type: object
      additionalProperties: false
      properties:
        x: { type: number, minimum: 0 }
        u: { type: number, minimum: 0 }
    Controller:
      type: object
      additionalProperties: false
      required: [id, job_id, certified, verdict, input_dim, output_dim, state_set, controller_sha256, created_at]
      $ref: "#/components/schemas/AssumptionsIffConditional"
      properties:
        id: { type: string }
        job_id: { type: string }
        certified: { type: boolean, description: "True for the verdict `certified` only." }
        verdict: { $ref: "#/components/schemas/Verdict" }
        assumptions:
          type: array
          minItems: 1
          items: { $ref: "#/components/schemas/Assumption" }
          description: What a `certified_under_assumptions` verdict rests on (absent otherwise).
        input_dim: { type: integer }
        output_dim: { type: integer }
        state_set: { $ref: "#/components/schemas/Box" }
        controller_sha256: { type: string }
        created_at: { $ref: "#/components/schemas/Timestamp" }
    ControllerList:
      type: object
      additionalProperties: false
      required: [items]
      properties:
        items: { type: array, items: { $ref: "#/components/schemas/Controller" } }
        next_cursor: { type: string }
    SourceController:
      description: |
        Exactly one of `linear` (`u = sat_U(gain·x + offset)`), `expression`
        (one per input, in `x1..xn` and `params`) or `mlp` (weights).
        Outputs are saturated to the source input set.
      type: object
      additionalProperties: false
      properties:
        linear:
          type: object
          additionalProperties: false
          required: [gain]
          properties:
            gain: { $ref: "#/components/schemas/Matrix" }
            offset: { type: array, items: { type: number } }
        expression: { type: array, items: { type: string } }
        params: { type: object, additionalProperties: { type: number }, default: {} }
        mlp: { $ref: "#/components/schemas/Weights" }
        lipschitz: { type: number, minimum: 0, description: "Declared; checked by sampling, used only where none can be derived (see SystemLipschitz)." }
      oneOf:
        - required: [linear]
        - required: [expression]
        - required: [mlp]
    Source:
      type: object
      additionalProperties: false
      required: [dynamics, input_set, controller]
      properties:
        dynamics: { $ref: "#/components/schemas/SourceDynamics" }
        input_set: { $ref: "#/components/schemas/Box" }
        controller: { $ref: "#/components/schemas/SourceController" }
        lipschitz: { $ref: "#/components/schemas/SystemLipschitz" }
    Target:
      type: object
      additionalProperties: false
      required: [dynamics, input_set]
      properties:
        dynamics: { $ref: "#/components/schemas/TargetDynamics" }
        input_set: { $ref: "#/components/schemas/Box" }
        lipschitz: { $ref: "#/components/schemas/SystemLipschitz" }
        disturbance:
          description: >-
            A box W (state dimension) added to every next state of the target: the
            certificate holds for every w in W (docs/design.md §9). Absent: no
            disturbance.
          allOf: [{ $ref: "#/components/schemas/Box" }]
    Condition:
      description: |
        `decrease` (γ = 0 on X, the paper's form), `invariance` (γ = 1 on the
        zero sublevel set; the default) or a contraction with factor γ.
      default: invariance
      oneOf:
        - type: string
          enum: [decrease, invariance]
        - type: object
          additionalProperties: false
          required: [contraction]
          properties:
            contraction:
              type: object
              additionalProperties: false
              required: [gamma, region]
              properties:
                gamma: { type: number, minimum: 0, maximum: 1 }
                region: { type: string, enum: [sublevel, state_set] }
    Barrier:
      description: Exactly one of `quadratic` (`(x−c)ᵀP(x−c) − r`), `expression` or `mlp`.
      type: object
      additionalProperties: false
      required: [eta]
      properties:
        quadratic:
          type: object
          additionalProperties: false
          required: [P, r]
          properties:
            P:
              allOf: [{ $ref: "#/components/schemas/Matrix" }]
              description: >-
                n×n, positive definite. `B` depends only on the symmetric part `(P + Pᵀ)/2`, and
                that is how `P` is read, once, by everything: symmetric, upper-triangular
                (`P[i][j] = 2·S[i][j]` above the diagonal, 0 below) and lower-triangular
                writings of the same form are the same barrier. Each pair's mean
                `(P[i][j] + P[j][i])/2` must be exactly a double (it is when the pair is equal or
                one of it is 0), or the entry is refused with the way to write it. Positive
                definiteness is proven by Cholesky's recurrence in interval arithmetic, so it is
                decided alike at every scale of `P`.
            r: { type: number, exclusiveMinimum: 0 }
            center: { type: array, items: { type: number }, description: Default the origin. }
        expression: { type: string }
        params: { type: object, additionalProperties: { type: number }, default: {} }
        mlp: { $ref: "#/components/schemas/Weights" }
        eta: { type: number, exclusiveMinimum: 0 }
        condition: { $ref: "#/components/schemas/Condition" }
        lipschitz: { type: number, exclusiveMinimum: 0, description: "Declared; checked by sampling, used only where none can be derived (see SystemLipschitz)." }
      oneOf:
        - required: [quadratic]
        - required: [expression]
        - required: [mlp]
    Weights:
      description: >-
        A ReLU MLP, `clamp(W_L σ(… σ(W_1 x + b_1) …) + b_L, output_bounds)`. As a served
        controller (`/control`, `cbc-transfer verify`) it is checked against its job, never
        trusted because its sha matches its certificate: `input_dim` must be the state's
        dimension, `output_dim` the target input's, and `output_bounds` must be given and lie
        inside the target's input set (a refusal names the field: 422, or exit 4 from
        `verify`). Normalisation is folded into the first and last layers; there is no
        separate field for it. Beyond the schema, the shapes must chain (a 422 names the
        layer): each row as long as the layer's input (`input_dim` for the first), one
        bias per row, the last layer's rows `output_dim`, `output_bounds` of that length.
      type: object
      additionalProperties: false
      required: [input_dim, output_dim, activation, layers]
      properties:
        input_dim: { type: integer, minimum: 1, maximum: 18446744073709551615 }
        output_dim: { type: integer, minimum: 1, maximum: 18446744073709551615 }
        activation: { type: string, const: relu }
        layers:
          type: array
          minItems: 1
          items:
            type: object
            additionalProperties: false
            required: [weights, biases]
            properties:
              weights:
                type: array
                minItems: 1
                items: { type: array, items: { type: number } }
                description: One row per output of the layer, each as long as the layer's input.
              biases: { type: array, items: { type: number }, description: One per row. }
        output_bounds: { $ref: "#/components/schemas/Box" }

    # ----- jobs -----------------------------------------------------------
    JobStatus:
      type: string
      enum: [queued, running, certified, certified_under_assumptions, not_certified, failed, cancelled]
      description: >-
        `queued → running → certified | certified_under_assumptions | not_certified | failed |
        cancelled`; the three verdicts as in the certificate.
    JobAccepted:
      type: object
      additionalProperties: false
      required: [id, status]
      properties:
        id: { type: string }
        status: { $ref: "#/components/schemas/JobStatus" }
    Progress:
      description: >-
        The last progress report; `E` and `bound` are known after a certificate check,
        and once the job has a controller they are its final certificate's.
      type: object
      additionalProperties: false
      required: [phase, iteration, max_iterations, loss, E, bound, eta, elapsed_s, fraction]
      properties:
        phase:
          description: >-
            What the job is doing while it runs; `ended` once its status is its end
            (certified, certified_under_assumptions, not_certified, failed, cancelled).
            Null before the first report.
          oneOf:
            - { type: string, enum: [source_check, training, certifying, ended] }
            - { type: "null" }
        iteration: { type: integer, minimum: 0 }
        max_iterations: { type: integer, minimum: 0 }
        loss: { type: [number, "null"] }
        E: { type: [number, "null"] }
        bound: { type: [number, "null"] }
        eta: { type: number }
        elapsed_s: { type: number, minimum: 0 }
        fraction:
          type: [number, "null"]
          description: >-
            Fraction of the current phase done, where it is known. While a local pass
            is certified in shards by several processes (Postgres), the certifying
            fraction counts the blocks of the shards this job's own process certified.
        simulator:
          description: >-
            For a target known only through a simulator, what was asked of it so far
            (answered calls, retried attempts, states simulated, seconds spent waiting,
            and states answered from states already simulated, without a call).
          type: object
          additionalProperties: false
          required: [calls, retries, states, wait_s]
          properties:
            calls: { type: integer, minimum: 0 }
            retries: { type: integer, minimum: 0 }
            states: { type: integer, minimum: 0 }
            wait_s: { type: number, minimum: 0 }
            reused: { type: integer, minimum: 0 }
    Job:
      type: object
      additionalProperties: false
      required: [id, name, status, progress, cancel_requested, attempts, created_at, updated_at]
      properties:
        id: { type: string }
        name: { type: string }
        status: { $ref: "#/components/schemas/JobStatus" }
        progress: { $ref: "#/components/schemas/Progress" }
        controller_id:
          type: string
          description: Present once the job has a verdict (certified, certified_under_assumptions, not_certified).
        error:
          type: string
          description: Why the job failed (e.g. the source certificate does not hold).
        problems:
          type: array
          description: >-
            For a job that failed because of its document (the source certificate does not
            hold, a declared constant is refuted): every problem with its JSON pointer, as a
            422 of `POST /v1/checks` lists them.
          items: { $ref: "#/components/schemas/LocatedProblem" }
        cancel_requested: { type: boolean }
        attempts:
          type: integer
          minimum: 0
          description: |
            Runs of this job that did not end in a clean hand-back at shutdown
            (a crash counts; after 3 the job fails).
        created_at: { $ref: "#/components/schemas/Timestamp" }
        updated_at: { $ref: "#/components/schemas/Timestamp" }
    JobList:
      type: object
      additionalProperties: false
      required: [items]
      properties:
        items: { type: array, items: { $ref: "#/components/schemas/Job" } }
        next_cursor: { type: string }
    Timestamp:
      type: string
      description: RFC 3339, UTC, milliseconds.
      pattern: "^\\d{4}-\\d{2}-\\d{2}T\\d{2}:\\d{2}:\\d{2}\\.\\d{3}Z$"

    # ----- controllers ----------------------------------------------------
    Verdict:
      type: string
      enum: [certified, certified_under_assumptions, not_certified]
      description: >-
        `certified_under_assumptions`: the bound closed only because a declared Lipschitz
        constant was used where nothing could be derived; it holds only if every listed
        assumption does. Never to be read as `certified`.
    Assumption:
      description: A declared constant a verdict rests on, with what sampling saw of it.
      type: object
      additionalProperties: false
      required: [constant, path, value, evidence]
      properties:
        constant: { type: string, description: "Its name, e.g. L_B_hull or L_u_hat." }
        path: { type: string, description: Where the job declares it (a JSON pointer). }
        value: { type: number }
        excess_within_rounding:
          type: boolean
          default: false
          description: >-
            Present (true) when the largest sampled quotient exceeds `value` by no more than
            `evidence.rounding`: rounding of the computed values can explain the excess, so it
            does not refute the declaration.
        evidence:
          type: object
          additionalProperties: false
          required: [pairs, max_quotient, witness]
          description: >-
            Sampled difference quotients; sampling can refute a constant, never prove it. A
            declaration is refuted (the job is refused, naming the pair) when some pair's exact
            quotient is proven above it: its computed quotient less that pair's rounding bound.
          properties:
            pairs: { type: integer, minimum: 0 }
            max_quotient: { type: number }
            rounding:
              type: number
              minimum: 0
              default: 0
              description: >-
                How far `max_quotient` may lie above the exact quotient of its pair: the rounding
                bound of the map's two computed values over the domain (0 for a simulator, whose
                answers are the target by definition) and of the quotient itself.
            witness:
              type: array
              minItems: 2
              maxItems: 2
              items: { type: array, items: { type: number } }
              description: The pair of points where the largest quotient was seen.
    AssumptionsIffConditional:
      description: "`assumptions` is present exactly when the verdict is certified_under_assumptions."
      if:
        required: [verdict]
        properties: { verdict: { const: certified_under_assumptions } }
      then: { required: [assumptions] }
      else: { not: { required: [assumptions] } }
    Constant:
      type: object
      required: [value, provenance]
      properties:
        value: { type: number }
        provenance: { type: string, enum: [exact, derived, declared] }
    Certificate:
      description: What was proven, how, and with which constants (docs/design.md §2).
      type: object
      required: [verdict, method, condition, eta, bound, margin, bounds, E, eps, cells, bound_form,
                 lipschitz, source_check, next_states, worst_cell, rounding, reason, training,
                 controller_sha256, job_sha256, version]
      properties:
        verdict: { $ref: "#/components/schemas/Verdict" }
        method: { type: string, enum: [paper, mismatch, local] }
        condition: {}
        eta: { type: number }
        bound:
          type: number
          description: >-
            The deciding method's bound on B(f̂(x,k̂(x))) − B(f(x,k(x))) over R: L_B·(…) for
            paper and mismatch; for local the largest box bound (see bound_form).
        margin: { type: number, description: "η − bound; certified only if positive." }
        bounds:
          type: object
          required: [paper, mismatch, local]
          properties:
            paper: { type: number }
            mismatch: { type: number }
            local: { type: [number, "null"] }
        E: { type: number, description: "max ‖d(x_i)‖ over relevant cell centres." }
        eps: { type: number }
        cells:
          type: object
          required: [total, relevant, refined, boxes_evaluated]
          properties:
            total: { type: integer }
            relevant: { type: integer }
            refined: { type: integer }
            boxes_evaluated: { type: integer }
        bound_form:
          type: string
          description: >-
            How the local pass bounds one box from its per-coordinate bounds δ_i on |d_i|:
            L_B·max δ_i, and for "invariance" with a quadratic barrier also the directional
            2·sqrt(r·Σ|P_ij|δ_iδ_j), whichever is smaller.
        lipschitz:
          type: object
          description: Each constant with its value and provenance.
          additionalProperties: {}
        source_check: {}
        next_states:
          type: object
          required: [inside_state_set, method]
          properties:
            inside_state_set: { type: boolean }
            method: { type: string }
        worst_cell:
          oneOf:
            - type: "null"
            - type: object
              description: The leaf box of the local pass with the largest bound.
              required: [lower, upper, delta, bound]
              properties:
                lower: { type: array, items: { type: number } }
                upper: { type: array, items: { type: number } }
                delta: { type: number, description: "The box's bound on ‖d‖." }
                bound: { type: number, description: "The box's bound (bound_form)." }
        rounding: { type: string }
        reason: { type: [string, "null"] }
        assumptions:
          type: array
          items: { $ref: "#/components/schemas/Assumption" }
          description: >-
            Declared constants the verdict rests on: non-empty exactly when the verdict is
            certified_under_assumptions (absent in certificates older than this field).
        warnings:
          type: array
          items: { type: string }
          description: Declared constants that were checked but not used, in words.
        tightening:
          description: >-
            The refinement of the worst accepted boxes after the verdict, which brings the
            reported bound near what the network does; null when the local pass did not certify
            (absent in certificates older than this field).
          oneOf:
            - type: "null"
            - type: object
              required: [before, after, bisections, boxes, seconds, stopped]
              properties:
                before: { type: number }
                after: { type: number }
                bisections: { type: integer, minimum: 0 }
                boxes: { type: integer, minimum: 0 }
                seconds: { type: number, minimum: 0 }
                stopped: { type: string, enum: [stopped_falling, unkept_leaves, budget, cancelled] }
        simulator:
          description: >-
            For a simulated target: what the transfer asked of the simulator (answered
            calls, retried attempts, states simulated, seconds spent waiting, states
            answered from states already simulated — the same state and input, bit for
            bit — without a call). Absent otherwise.
          type: object
          required: [calls, retries, states, wait_s]
          properties:
            calls: { type: integer, minimum: 0 }
            retries: { type: integer, minimum: 0 }
            states: { type: integer, minimum: 0 }
            wait_s: { type: number, minimum: 0 }
            reused: { type: integer, minimum: 0 }
        simulation:
          description: >-
            For a simulated target: where its states went. `cells_per_state` is the
            relevant cells over the states simulated in the whole transfer;
            `cells_refined` the cells the final local pass bisected below cell size and
            `states_per_refined_cell` the boxes below cell size (one simulated state
            each) per such cell. Absent otherwise.
          type: object
          required: [cells_per_state, cells_refined, states_per_refined_cell]
          properties:
            cells_per_state: { type: number, minimum: 0 }
            cells_refined: { type: integer, minimum: 0 }
            states_per_refined_cell: { type: number, minimum: 0 }
        training: {}
        history:
          type: array
          maxItems: 512
          items: { $ref: "#/components/schemas/HistoryPoint" }
          description: >-
            Loss, E and the bound at each certificate check of training (empty in certificates
            written by 0.3.0 or older and in those `verify` recomputes).
        map: { $ref: "#/components/schemas/CertificationMap" }
        family: { $ref: "#/components/schemas/FamilyReport" }
        controller_sha256: { type: string }
        job_sha256: { type: string }
        version: { type: string }
    FamilyInfo:
      type: object
      required: [parameters]
      properties:
        parameters:
          type: array
          description: The intervals of Θ (empty for one plant), each with its document path.
          items:
            type: object
            additionalProperties: false
            required: [name, path, lower, upper]
            properties:
              name: { type: string, description: "The parameter, or `A[i][j]` / `B[i][j]`." }
              path: { type: string }
              lower: { type: number }
              upper: { type: number }
        disturbance: { $ref: "#/components/schemas/Box" }
    FamilyReport:
      description: >-
        The family of plants and the disturbance W the certificate holds for (absent for
        one plant without a disturbance), what no single controller removes, and how far
        beyond the stated tolerances the controller holds (docs/design.md §9).
      allOf:
        - { $ref: "#/components/schemas/FamilyInfo" }
        - type: object
          properties:
            irreducible: { $ref: "#/components/schemas/Irreducible" }
            robustness:
              type: object
              additionalProperties: false
              required: [scale, searched, passes, statement]
              properties:
                scale: { type: number, minimum: 0, description: The largest scale a pass certified (0 when none). }
                searched: { type: array, items: { type: number }, minItems: 2, maxItems: 2 }
                passes:
                  type: array
                  items:
                    type: object
                    additionalProperties: false
                    required: [scale, certified, bound, boxes]
                    properties:
                      scale: { type: number }
                      certified: { type: boolean }
                      bound: { type: [number, "null"] }
                      boxes: { type: integer, minimum: 0 }
                statement: { type: string }
    Irreducible:
      description: >-
        Lower bounds, before training, of what no single controller removes: the mismatch
        min_v max_{θ,w} ‖f − f̂_θ(x, v) − w‖ and the rise of B over the source's next state,
        at the states bounded. `impossible` (rise ≥ η at a state of R: no controller can meet the
        engine's bound with this barrier, which is not a proof that no controller is safe)
        refuses the job.
      type: object
      additionalProperties: false
      required: [mismatch, mismatch_at, rise, rise_at, eta, allowance, members, states, impossible]
      properties:
        mismatch: { type: number, minimum: 0 }
        mismatch_at: { type: array, items: { type: number } }
        rise: { type: [number, "null"] }
        rise_at: { type: array, items: { type: number } }
        eta: { type: number }
        allowance: { type: number, description: "η / L_B, the mismatch a global bound allows." }
        members: { type: integer, minimum: 0 }
        states: { type: integer, minimum: 0 }
        impossible: { type: boolean }
    JobHistory:
      type: object
      additionalProperties: false
      required: [job_id, eta, points]
      properties:
        job_id: { type: string }
        eta: { type: number }
        points:
          type: array
          maxItems: 512
          items: { $ref: "#/components/schemas/HistoryPoint" }
        final_bound:
          type: number
          description: >-
            The certificate's bound, once the job has a controller: tightening after the
            last check lowers it, often by orders of magnitude (the training figure marks it).
    HistoryPoint:
      type: object
      required: [iteration, loss, E, bound]
      properties:
        iteration: { type: integer, minimum: 0 }
        loss: { type: [number, "null"], description: "The mini-batch loss of the last iteration." }
        E: { type: [number, "null"], description: "E of the check (on its sample, or on all relevant cells); null unless finite." }
        bound: { type: [number, "null"], description: "The check's bound; at least η where its sample failed; null where unbounded." }
    MapBox:
      type: object
      required: [lower, upper, ratio]
      properties:
        lower: { type: array, minItems: 2, maxItems: 2, items: { type: number } }
        upper: { type: array, minItems: 2, maxItems: 2, items: { type: number } }
        ratio: { type: [number, "null"], description: "bound ÷ η; null where unbounded or undefined." }
    CertificationMap:
      description: >-
        A raster of columns × rows pixels over two coordinates (`axes`, 0-based) of the state set,
        row by row from lower[1] up: for more than two dimensions the projection (each pixel holds
        the largest value over the other coordinates). Its size does not grow with the number of
        cells (64 × 64 pixels, at most 256 failed boxes); absent in certificates written by 0.3.0 or older.
      type: object
      required: [axes, lower, upper, columns, rows, accepted, failed, failed_boxes, failed_total]
      properties:
        axes: { type: array, minItems: 2, maxItems: 2, items: { type: integer, minimum: 0 } }
        lower: { type: array, minItems: 2, maxItems: 2, items: { type: number } }
        upper: { type: array, minItems: 2, maxItems: 2, items: { type: number } }
        columns: { type: integer, minimum: 1 }
        rows: { type: integer, minimum: 1 }
        accepted:
          type: array
          items: { type: [number, "null"] }
          description: >-
            Per pixel the largest bound ÷ η of the accepted boxes meeting it, rounded up to 1/1000,
            as the pass accepted them (tightening lowers the worst further); null where none does.
        failed:
          type: array
          items: { type: integer, minimum: 0 }
          description: Per pixel the number of failed boxes meeting it.
        failed_boxes:
          type: array
          maxItems: 256
          items: { $ref: "#/components/schemas/MapBox" }
          description: The failed boxes with the largest bounds, worst first.
        failed_total: { type: integer, minimum: 0 }
    ControlRequest:
      description: Exactly one of `x` (a state) or `xs` (up to 10000 states).
      type: object
      additionalProperties: false
      oneOf:
        - required: [x]
        - required: [xs]
      properties:
        x: { type: array, items: { type: number } }
        xs: { type: array, maxItems: 10000, items: { type: array, items: { type: number } } }
    ControlResponse:
      description: "`u` for an `x` query, `us` for an `xs` query."
      type: object
      additionalProperties: false
      required: [certified, verdict, controller_id]
      oneOf:
        - required: [u]
        - required: [us]
      $ref: "#/components/schemas/AssumptionsIffConditional"
      properties:
        u: { type: array, items: { type: number } }
        us: { type: array, items: { type: array, items: { type: number } } }
        certified:
          type: boolean
          description: Whether the answering controller is plainly `certified` (false under assumptions).
        verdict: { $ref: "#/components/schemas/Verdict" }
        assumptions:
          type: array
          minItems: 1
          items: { type: string }
          description: Names of the declared constants a `certified_under_assumptions` verdict rests on.
        family:
          description: >-
            The family of plants (and disturbance) the answering controller is certified
            for; absent for one plant.
          allOf: [{ $ref: "#/components/schemas/FamilyInfo" }]
        controller_id: { type: string }
        snapshot_age_s:
          type: number
          minimum: 0
          description: >-
            Answers through a deployment only: seconds since this process last
            read the deployments completely from a shared (Postgres) database;
            0 on SQLite, where this process makes every change itself. While
            the database is out of reach the snapshot keeps answering and this
            grows, unless the operator set `CBC_TRANSFER_CONTROL_MAX_AGE_S`
            (then 503 past it).

    # ----- deployments ----------------------------------------------------
    DeploymentRequest:
      type: object
      additionalProperties: false
      required: [controller_id]
      properties:
        controller_id: { type: string }
        accept_assumptions:
          type: boolean
          default: false
          description: >-
            Needed (true) to deploy a controller that is certified_under_assumptions: the
            caller accepts that its safety rests on the listed declared constants.
        rebind:
          type: boolean
          default: false
          description: >-
            Needed (true) to deploy a controller made for another plant than the one the
            name drives: the name is bound to the controller's plant from then on, and the
            history records the change as `rebind`.
    Plant:
      type: [string, "null"]
      pattern: "^(system:[A-Za-z0-9][A-Za-z0-9._:/-]{0,99}|sha256:[0-9a-f]{64})$"
      description: >-
        A plant: `system:` and the job's declared `system`, or `sha256:` and the
        fingerprint of the job's `target` and `state_set`.
    Deployment:
      type: object
      additionalProperties: false
      required: [name, controller_id, revision, plant, plant_label, created_at, updated_at]
      properties:
        name: { type: string }
        controller_id: { type: string }
        revision: { type: integer, minimum: 1 }
        plant:
          $ref: "#/components/schemas/Plant"
          description: >-
            The plant the name drives. null for a name deployed before names were bound
            and not changed since: its next change binds it to the plant of the controller
            it serves then.
        plant_label:
          type: [string, "null"]
          description: The plant for people (the declared system, or the name of the job whose target it is).
        created_at: { $ref: "#/components/schemas/Timestamp" }
        updated_at: { $ref: "#/components/schemas/Timestamp" }
    DeploymentList:
      type: object
      additionalProperties: false
      required: [items]
      properties:
        items: { type: array, items: { $ref: "#/components/schemas/Deployment" } }
    DeploymentChange:
      type: object
      additionalProperties: false
      required: [revision, action, from_controller_id, to_controller_id, changed_by, changed_at]
      properties:
        revision: { type: integer, minimum: 1 }
        action:
          type: string
          enum: [deploy, rebind, rollback, undeploy, recorded]
          description: >-
            `rebind`: a deploy of a controller made for another plant, asked for with
            `rebind: true`; `undeploy`: the name served nothing from then on; `recorded`:
            a revision made before the history was kept (what it replaced is unknown).
        from_controller_id:
          type: [string, "null"]
          description: What the change replaced; null when it created the name (or is `recorded`).
        to_controller_id:
          type: [string, "null"]
          description: What the change deployed; null for an undeploy.
        plant:
          $ref: "#/components/schemas/Plant"
          description: The plant the name is bound to after the change (absent for changes made before names were bound).
        plant_label: { type: string }
        changed_by:
          type: string
          description: "`api` (the API token), `anonymous` (a server without tokens) or `migration`."
        request_id: { type: string, description: The request's `x-request-id`, as in the access log. }
        changed_at: { $ref: "#/components/schemas/Timestamp" }
    DeploymentHistory:
      type: object
      additionalProperties: false
      required: [items]
      properties:
        items: { type: array, items: { $ref: "#/components/schemas/DeploymentChange" } }
        next_cursor: { type: string }

    # ----- checks ---------------------------------------------------------
    CheckReport:
      description: What `cbc-transfer check` prints, for a document whose source certificate holds.
      type: object
      additionalProperties: false
      required: [name, job_sha256, dimensions, cells, constants, assumptions, warnings, source, elapsed_s]
      properties:
        name: { type: string }
        job_sha256: { type: string }
        dimensions:
          type: object
          additionalProperties: false
          required: [state, source_input, target_input]
          properties:
            state: { type: integer, minimum: 1 }
            source_input: { type: integer, minimum: 1 }
            target_input: { type: integer, minimum: 1 }
        cells:
          type: object
          additionalProperties: false
          required: [eps, total, relevant, source_check_eps, source_check_cells]
          properties:
            eps: { type: number }
            total: { type: number, description: Cells of the certification grid (never materialised). }
            relevant: { type: integer, minimum: 0, description: Of those, the cells that may meet the region R. }
            source_check_eps: { type: number }
            source_check_cells: { type: number }
        constants:
          type: object
          description: Each Lipschitz constant (∞-norm) with its value and provenance.
          additionalProperties: { $ref: "#/components/schemas/Constant" }
        assumptions:
          type: array
          description: Declared constants a job's verdict would rest on.
          items: { $ref: "#/components/schemas/Assumption" }
        warnings: { type: array, items: { type: string } }
        source: { $ref: "#/components/schemas/SourceReport" }
        family: { $ref: "#/components/schemas/FamilyReport" }
        elapsed_s: { type: number, minimum: 0 }
    SourceReport:
      type: object
      additionalProperties: false
      required: [passed, initial, unsafe, condition, next_states_in_state_set, next_states_method]
      properties:
        passed: { type: boolean }
        initial: { $ref: "#/components/schemas/ConditionReport" }
        unsafe: { $ref: "#/components/schemas/ConditionReport" }
        condition: { $ref: "#/components/schemas/ConditionReport" }
        next_states_in_state_set: { type: boolean }
        next_states_method: { type: string }
    ConditionReport:
      type: object
      additionalProperties: false
      required: [passed, verified_eta, margin, method, cells_checked, cells_failed, worst]
      properties:
        passed: { type: boolean }
        verified_eta: { type: number, description: "The largest eta this condition verifies." }
        margin: { type: number, description: "verified_eta − eta." }
        method: { type: string }
        cells_checked: { type: integer, minimum: 0 }
        cells_failed: { type: integer, minimum: 0 }
        worst:
          oneOf:
            - type: object
              additionalProperties: false
              required: [lower, upper, value]
              properties:
                lower: { type: array, items: { type: number } }
                upper: { type: array, items: { type: number } }
                value: { type: number }
            - { type: "null" }

    # ----- operations -----------------------------------------------------
    Health:
      type: object
      required: [status, version]
      properties:
        status: { type: string, const: ok }
        version: { type: string }
    Readiness:
      type: object
      required: [status, database, workers]
      properties:
        status: { type: string, const: ready }
        database: { type: string }
        workers: { type: string, description: "alive/expected" }
    Problem:
      description: RFC 9457 problem details.
      type: object
      required: [type, title, status, detail]
      properties:
        type: { type: string }
        title: { type: string }
        status: { type: integer }
        detail: { type: string }
        assumptions:
          type: array
          items: { $ref: "#/components/schemas/Assumption" }
          description: The assumptions a refused deployment would have accepted (409 only).
        problems:
          type: array
          items: { $ref: "#/components/schemas/LocatedProblem" }
    LocatedProblem:
      type: object
      additionalProperties: false
      required: [path, message]
      properties:
        path: { type: string, description: "A JSON pointer into the request body ('' = the whole body)." }
        message: { type: string }
