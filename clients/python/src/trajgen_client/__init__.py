"""trajgen-client: sync and async clients for the trajgen planning service, REST and gRPC.

    from trajgen_client import RestClient
    with RestClient("http://127.0.0.1:8000") as client:
        result = client.generate([[5.0, 1.0, 0.2]], num_samples=50)   # result.states: (1, 50, 5)
"""

from trajgen_client._base import AsyncClient as AsyncClient
from trajgen_client._base import SyncClient as SyncClient
from trajgen_client._config import DEFAULT_RETRY as DEFAULT_RETRY
from trajgen_client._config import DEFAULT_TIMEOUT_S as DEFAULT_TIMEOUT_S
from trajgen_client._config import VERSION as __version__
from trajgen_client._config import RetryPolicy as RetryPolicy
from trajgen_client._errors import DeadlineExceeded as DeadlineExceeded
from trajgen_client._errors import InvalidRequest as InvalidRequest
from trajgen_client._errors import Overloaded as Overloaded
from trajgen_client._errors import PayloadTooLarge as PayloadTooLarge
from trajgen_client._errors import ServerError as ServerError
from trajgen_client._errors import TrajgenClientError as TrajgenClientError
from trajgen_client._errors import Unauthenticated as Unauthenticated
from trajgen_client._errors import Unavailable as Unavailable
from trajgen_client._grpc import AsyncGrpcClient as AsyncGrpcClient
from trajgen_client._grpc import GrpcClient as GrpcClient
from trajgen_client._rest import AsyncRestClient as AsyncRestClient
from trajgen_client._rest import RestClient as RestClient
from trajgen_client._types import PROFILE_LIMITS as PROFILE_LIMITS
from trajgen_client._types import Cost as Cost
from trajgen_client._types import CostTerms as CostTerms
from trajgen_client._types import GenerateResult as GenerateResult
from trajgen_client._types import ModelRef as ModelRef
from trajgen_client._types import ObstacleCost as ObstacleCost
from trajgen_client._types import OptimizeResult as OptimizeResult
from trajgen_client._types import PreferredGoalCost as PreferredGoalCost
from trajgen_client._types import SmoothnessCost as SmoothnessCost
from trajgen_client._types import SpeedProfile as SpeedProfile
from trajgen_client._types import Timing as Timing
from trajgen_client._types import TrackingCost as TrackingCost
from trajgen_client._types import Vehicle as Vehicle

__all__ = [
    "DEFAULT_RETRY", "DEFAULT_TIMEOUT_S", "PROFILE_LIMITS", "AsyncClient", "AsyncGrpcClient",
    "AsyncRestClient", "Cost", "CostTerms", "DeadlineExceeded", "GenerateResult", "GrpcClient",
    "InvalidRequest", "ModelRef", "ObstacleCost", "OptimizeResult", "Overloaded",
    "PayloadTooLarge", "PreferredGoalCost", "RestClient", "RetryPolicy", "ServerError",
    "SmoothnessCost", "SpeedProfile", "SyncClient", "Timing", "TrackingCost",
    "TrajgenClientError", "Unauthenticated", "Unavailable", "Vehicle", "__version__",
]
