-- An operator cancels a job. ARGV[3..4]: job id, who. A planned, queued or running job
-- ends as failed with failure class 'cancelled' (re-queueable like any failed job). A
-- running attempt's token is fenced off here: its owner's next heartbeat is refused,
-- which kills its Blender, and nothing it made is promoted or recorded.
-- Returns {'ok', previous state}, {'state', state} (already finished) or {'missing', ''}.
local id, who = ARGV[3], ARGV[4]
local k = jkey(id)
local j = redis.call('HMGET', k, 'state', 'run', 'group')
local from = j[1]
if not from then return {'missing', ''} end
if from ~= 'planned' and from ~= 'queued' and from ~= 'running' then return {'state', from} end
local msg = 'cancelled by ' .. who
redis.call('HSET', k, 'failure_class', 'cancelled', 'message', msg, 'finished_at', NOW,
  'cancelled_by', who, 'cancelled_at', NOW)
if from == 'running' then
  finish_attempt(id, {outcome = 'cancelled', failure_class = 'cancelled', message = msg,
    infrastructure = false})
  end_ownership(id)
end
move(id, j[2], j[3], from, 'failed')
event(j[2], id, 'failed', {'from', from, 'to', 'failed', 'failure_class', 'cancelled',
  'message', msg, 'by', who})
return {'ok', from}
